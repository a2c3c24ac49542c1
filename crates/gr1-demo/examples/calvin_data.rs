//! A CALVIN split folder of the world at CALVIN's camera sizes (static 200 px, gripper 84 px),
//! for timing the data readers on realistic frames (`gr1 data bench`); the demo itself records
//! at its model's 48 px.
//!
//! ```sh
//! cargo run --release -p gr1-demo --example calvin_data -- /tmp/calvin200 40
//! gr1 data convert --calvin /tmp/calvin200 --to-lerobot /tmp/calvin200_lerobot
//! gr1 data bench --calvin /tmp/calvin200 --lerobot /tmp/calvin200_lerobot
//! ```
//!
//! Arguments: the output folder (it must not exist) and the number of episodes (default 40,
//! 4 articulated tasks each, seed 0).

use std::path::PathBuf;

use gr1_demo::config::DemoConfig;
use gr1_demo::generate::write_split;
use gr1_sim::episode::CameraSizes;

fn main() -> gr1_demo::Result<()> {
    let mut args = std::env::args().skip(1);
    let Some(out) = args.next().map(PathBuf::from) else {
        eprintln!("usage: calvin_data OUT [EPISODES]");
        std::process::exit(2);
    };
    let episodes = match args.next().map(|a| a.parse::<usize>()) {
        None => 40,
        Some(Ok(n)) if n > 0 => n,
        Some(_) => {
            eprintln!("EPISODES must be a positive number");
            std::process::exit(2);
        }
    };
    let sizes = CameraSizes {
        static_size: 200,
        gripper_size: 84,
    };
    let cfg = DemoConfig::quick();
    let (frames, segments) = write_split(
        &out,
        &cfg,
        0,
        episodes,
        sizes,
        &mut gr1_demo::Quiet,
        "episodes",
    )?;
    println!(
        "wrote {}: {episodes} episodes, {frames} frames, {segments} annotated segments",
        out.display()
    );
    Ok(())
}
