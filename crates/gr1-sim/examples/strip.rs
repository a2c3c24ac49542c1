//! Writes a PNG strip of the expert doing each task (static camera over gripper camera), for
//! looking at the world: `cargo run -p gr1-sim --example strip -- OUT_DIR [SIZE]`.

use gr1_sim::chain::run_expert;
use gr1_sim::expert::ExpertConfig;
use gr1_sim::render::{render_gripper, render_static};
use gr1_sim::{Scene, SimRng, Task, World};

fn main() {
    let mut args = std::env::args().skip(1);
    let out = std::path::PathBuf::from(args.next().unwrap_or_else(|| "strips".into()));
    let size: usize = args.next().map_or(96, |s| s.parse().expect("SIZE"));
    std::fs::create_dir_all(&out).expect("out dir");
    for task in Task::all() {
        let w0 = (0..)
            .map(|i| World::random(Scene::D, &mut SimRng::derive(1, i)))
            .find(|w| task.feasible(w))
            .unwrap();
        let mut w = w0.clone();
        let mut frames = Vec::new();
        let (ok, n) = run_expert(
            &mut w,
            task,
            ExpertConfig::default(),
            SimRng::new(2),
            300,
            |s, _| {
                frames.push((render_static(s, size), render_gripper(s, size)));
            },
        );
        frames.push((render_static(&w, size), render_gripper(&w, size)));
        let pick: Vec<_> = (0..8)
            .map(|k| &frames[k * (frames.len() - 1) / 7])
            .collect();
        let mut img = image::RgbImage::new((size * 8) as u32, (size * 2) as u32);
        for (k, (s, g)) in pick.iter().enumerate() {
            for (row, im) in [s, g].iter().enumerate() {
                for y in 0..size {
                    for x in 0..size {
                        let i = (y * size + x) * 3;
                        let p = image::Rgb([im.pixels[i], im.pixels[i + 1], im.pixels[i + 2]]);
                        img.put_pixel((k * size + x) as u32, (row * size + y) as u32, p);
                    }
                }
            }
        }
        img.save(out.join(format!("{}.png", task.name())))
            .expect("png");
        println!("{:28} success {ok} in {n} steps", task.name());
    }
}
