//! The fuzz targets: one per reader, each seeded from the committed fixtures, each running
//! the reader as gr1 runs it (the CALVIN split is opened and windows are loaded from it, a
//! checkpoint is read and built into a model). A target's `run` returns the reader's error
//! as text; a panic, an abort or a hang is the finding.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::Device;

use crate::mutate::{self, havoc};
use crate::rng::Rng;

/// A reader under test.
pub trait Target {
    /// Its name on the command line and in the corpus (`regressions/<name>/`).
    fn name(&self) -> &'static str;
    /// What it reads.
    fn about(&self) -> &'static str;
    /// Prepares the work folder (copies of fixtures) and the seeds.
    fn setup(&mut self, work: &Path) -> Result<(), String>;
    /// The fixture inputs.
    fn seeds(&self) -> &[Vec<u8>];
    /// A new input from a seed, by a mutation that knows the format.
    fn mutate(&self, rng: &mut Rng) -> Vec<u8>;
    /// Runs the reader on `input`: Ok, or its error as text.
    fn run(&self, input: &[u8]) -> Result<(), String>;
}

/// Every target, in the order they run.
pub fn all() -> Vec<Box<dyn Target>> {
    vec![
        Box::new(Npy::default()),
        Box::new(Npz::default()),
        Box::new(LangAnn::default()),
        Box::new(Calvin::default()),
        Box::new(Torch::default()),
        Box::new(Safetensors::default()),
        Box::new(Mcap::default()),
        Box::new(Clips::default()),
        Box::new(LeRobot::default()),
        Box::new(Wire::default()),
    ]
}

/// The target called `name` (also `canary`, which fails on purpose; see [`Canary`]).
pub fn by_name(name: &str) -> Option<Box<dyn Target>> {
    if name == "canary" {
        return Some(Box::new(Canary::default()));
    }
    all().into_iter().find(|t| t.name() == name)
}

fn fixture(path: &str) -> PathBuf {
    gr1_testkit::fixture(path)
}

fn read(path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), String> {
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}

fn copy_dir(src: &Path, dst: &Path) -> Result<(), String> {
    std::fs::create_dir_all(dst).map_err(|e| format!("{}: {e}", dst.display()))?;
    for e in std::fs::read_dir(src).map_err(|e| format!("{}: {e}", src.display()))? {
        let e = e.map_err(|e| e.to_string())?;
        let to = dst.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &to)?;
        } else {
            std::fs::copy(e.path(), &to).map_err(|e| format!("{}: {e}", to.display()))?;
        }
    }
    Ok(())
}

fn text<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// `bytes` with byte havoc, up to 4 KiB longer.
fn havoc_copy(rng: &mut Rng, bytes: &[u8]) -> Vec<u8> {
    let mut v = bytes.to_vec();
    havoc(rng, &mut v, &[], bytes.len() + 4096);
    v
}

/// Byte havoc on a seed, for the share of inputs no format mutation makes.
fn raw(rng: &mut Rng, seeds: &[Vec<u8>]) -> Vec<u8> {
    let mut v = rng.pick(seeds).clone();
    let len = v.len();
    havoc(rng, &mut v, seeds, len + 4096);
    v
}

/// The members of the first CALVIN episode file, decoded once.
fn episode_members() -> Result<Vec<(String, Vec<u8>)>, String> {
    let m = mutate::unzip(&read(&fixture("calvin/training/episode_0000000.npz"))?);
    if m.is_empty() {
        return Err("the fixture episode is not a zip".into());
    }
    Ok(m)
}

/// A mutation of an `.npz`: its members mutated as `.npy` files, repacked.
fn npz_mutation(rng: &mut Rng, members: &[(String, Vec<u8>)]) -> Vec<u8> {
    mutate::zip_members(rng, members, &|rng, _, bytes| {
        if rng.chance(0.7) {
            mutate::npy(rng, bytes)
        } else {
            havoc_copy(rng, bytes)
        }
    })
}

/// `.npy` arrays, parsed from bytes and converted as the readers convert them.
#[derive(Default)]
pub struct Npy {
    seeds: Vec<Vec<u8>>,
}

impl Target for Npy {
    fn name(&self) -> &'static str {
        "npy"
    }
    fn about(&self) -> &'static str {
        "one .npy array (gr1_data::npy::parse_npy, then to_f32 and to_i64)"
    }
    fn setup(&mut self, _: &Path) -> Result<(), String> {
        self.seeds = episode_members()?.into_iter().map(|(_, b)| b).collect();
        for f in ["ep_start_end_ids.npy", "ep_lens.npy"] {
            self.seeds
                .push(read(&fixture(&format!("calvin/training/{f}")))?);
        }
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        let seed = rng.pick(&self.seeds).clone();
        mutate::npy(rng, &seed)
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        let a = gr1_data::npy::parse_npy(input, Path::new("fuzz.npy"), "<file>").map_err(text)?;
        if !a.is_u8() {
            let _ = (a.to_f32(), a.to_i64());
        }
        Ok(())
    }
}

/// `.npz` archives as CALVIN's episode files are read.
#[derive(Default)]
pub struct Npz {
    seeds: Vec<Vec<u8>>,
    members: Vec<(String, Vec<u8>)>,
    path: PathBuf,
}

impl Target for Npz {
    fn name(&self) -> &'static str {
        "npz"
    }
    fn about(&self) -> &'static str {
        "a CALVIN episode .npz (gr1_data::npy::read_npz of the four arrays read per frame)"
    }
    fn setup(&mut self, work: &Path) -> Result<(), String> {
        self.members = episode_members()?;
        self.seeds = vec![read(&fixture("calvin/training/episode_0000000.npz"))?];
        self.path = work.join("episode.npz");
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        npz_mutation(rng, &self.members)
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        write(&self.path, input)?;
        let names = ["rgb_static", "rgb_gripper", "robot_obs", "rel_actions"];
        gr1_data::npy::read_npz(&self.path, &names).map_err(text)?;
        Ok(())
    }
}

/// The pickled language annotations (`auto_lang_ann.npy`).
#[derive(Default)]
pub struct LangAnn {
    seeds: Vec<Vec<u8>>,
    path: PathBuf,
}

impl Target for LangAnn {
    fn name(&self) -> &'static str {
        "lang_ann"
    }
    fn about(&self) -> &'static str {
        "the pickled annotations lang_annotations/auto_lang_ann.npy \
         (gr1_data::lang_ann::read_lang_annotations)"
    }
    fn setup(&mut self, work: &Path) -> Result<(), String> {
        self.seeds = vec![read(&fixture(
            "calvin/training/lang_annotations/auto_lang_ann.npy",
        ))?];
        self.path = work.join("auto_lang_ann.npy");
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        let seed = &self.seeds[0];
        match mutate::Npy::parse(seed) {
            Some(mut n) if rng.chance(0.85) => {
                n.data = mutate::pickle(rng, &n.data);
                n.to_bytes(0)
            }
            _ => mutate::npy(rng, seed),
        }
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        write(&self.path, input)?;
        gr1_data::lang_ann::read_lang_annotations(&self.path).map_err(text)?;
        Ok(())
    }
}

/// A CALVIN split folder: one of its files replaced, then the split opened, its windows cut
/// and two of them loaded and pre-processed as training loads them.
#[derive(Default)]
pub struct Calvin {
    folder: Folder,
    episode: Vec<(String, Vec<u8>)>,
}

/// A dataset folder whose inputs each replace one of its files: an input is the member's
/// index byte, then its new bytes.
#[derive(Default)]
struct Folder {
    root: PathBuf,
    /// `(file under root, its fixture bytes)`.
    members: Vec<(String, Vec<u8>)>,
    seeds: Vec<Vec<u8>>,
}

impl Folder {
    /// Reads the fixture bytes of `names` under `root`; each unchanged file is a seed.
    fn new(root: PathBuf, names: impl IntoIterator<Item = String>) -> Result<Self, String> {
        let members: Vec<(String, Vec<u8>)> = names
            .into_iter()
            .map(|n| Ok((n.clone(), read(&root.join(&n))?)))
            .collect::<Result<_, String>>()?;
        let seeds = (0..members.len())
            .map(|i| Self::input(i, &members[i].1))
            .collect();
        Ok(Self {
            root,
            members,
            seeds,
        })
    }

    fn input(i: usize, bytes: &[u8]) -> Vec<u8> {
        let mut v = vec![i as u8];
        v.extend_from_slice(bytes);
        v
    }

    /// A random member to mutate, and the input its new bytes make.
    fn mutate(
        &self,
        rng: &mut Rng,
        member: impl FnOnce(&mut Rng, &str, &[u8]) -> Vec<u8>,
    ) -> Vec<u8> {
        let i = rng.below(self.members.len());
        let (name, bytes) = &self.members[i];
        Self::input(i, &member(rng, name, bytes))
    }

    /// Writes the input's member, runs `read` on the folder, and puts the fixture back.
    fn run(
        &self,
        input: &[u8],
        read: impl FnOnce(&Path) -> Result<(), String>,
    ) -> Result<(), String> {
        let Some((&i, bytes)) = input.split_first() else {
            return Err("empty input".into());
        };
        let (name, original) = &self.members[i as usize % self.members.len()];
        let path = self.root.join(name);
        write(&path, bytes)?;
        let result = read(&self.root);
        write(&path, original)?;
        result
    }
}

/// The first and the last window of `source` (3 steps, 1 target frame, frames at
/// `image_size`), ready to load.
fn first_and_last_windows(
    source: Box<dyn gr1_data::source::FrameSource>,
    image_size: usize,
) -> gr1_data::window::WindowSource {
    use gr1_data::window::{windows, WindowConfig, WindowSource};
    let cfg = WindowConfig {
        seq_len: 3,
        delta_t: 1,
        image_size,
        ..WindowConfig::calvin()
    };
    let all: Vec<usize> = (0..source.segments().len()).collect();
    let w = windows(source.as_ref(), &all, &cfg);
    let picked = [w.first().cloned(), w.last().cloned()];
    WindowSource {
        source,
        windows: picked.into_iter().flatten().collect(),
        cfg,
    }
}

impl Target for Calvin {
    fn name(&self) -> &'static str {
        "calvin"
    }
    fn about(&self) -> &'static str {
        "a CALVIN split folder with one file replaced (CalvinSplit::open, windows, \
         WindowSource::load)"
    }
    fn setup(&mut self, work: &Path) -> Result<(), String> {
        let root = work.join("training");
        copy_dir(&fixture("calvin/training"), &root)?;
        let mut episodes: Vec<String> = std::fs::read_dir(&root)
            .map_err(text)?
            .filter_map(|e| e.ok()?.file_name().into_string().ok())
            .filter(|n| n.starts_with("episode_"))
            .collect();
        episodes.sort();
        let mut names = vec![
            "ep_start_end_ids.npy".to_string(),
            "ep_lens.npy".into(),
            "lang_annotations/auto_lang_ann.npy".into(),
        ];
        names.extend(episodes.first().cloned());
        names.extend(episodes.last().cloned());
        self.folder = Folder::new(root, names)?;
        self.episode = episode_members()?;
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.folder.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        self.folder.mutate(rng, |rng, name, bytes| {
            if name.ends_with(".npz") {
                npz_mutation(rng, &self.episode)
            } else if name.contains("lang_ann") && rng.chance(0.7) {
                match mutate::Npy::parse(bytes) {
                    Some(mut n) => {
                        n.data = mutate::pickle(rng, &n.data);
                        n.to_bytes(0)
                    }
                    None => bytes.to_vec(),
                }
            } else {
                mutate::npy(rng, bytes)
            }
        })
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        use gr1_data::loader::SampleSource as _;
        self.folder.run(input, |root| {
            let split = gr1_data::calvin::CalvinSplit::open(root).map_err(text)?;
            let src = first_and_last_windows(Box::new(split), 224);
            for k in 0..src.len() {
                src.load(k, 0).map_err(text)?;
            }
            Ok(())
        })
    }
}

/// PyTorch zip checkpoints (`.pt`), as `gr1 convert` reads them.
#[derive(Default)]
pub struct Torch {
    /// The members of each seed checkpoint.
    members: Vec<Vec<(String, Vec<u8>)>>,
    seeds: Vec<Vec<u8>>,
    path: PathBuf,
}

impl Target for Torch {
    fn name(&self) -> &'static str {
        "pt"
    }
    fn about(&self) -> &'static str {
        "a PyTorch zip checkpoint (gr1_model::sources::read_tensors of a .pt: data.pkl and \
         the storages)"
    }
    fn setup(&mut self, work: &Path) -> Result<(), String> {
        // A small checkpoint of gr1's writer (eight of the fixture's tensors), and the
        // official one of torch.save.
        let all = gr1_testkit::load_tensors(&gr1_testkit::tiny("model.safetensors"));
        let mut names: Vec<&String> = all.keys().collect();
        names.sort();
        let small: BTreeMap<String, candle_core::Tensor> = names
            .iter()
            .step_by(names.len() / 8 + 1)
            .map(|n| ((*n).clone(), all[*n].clone()))
            .collect();
        let small_path = work.join("small.pt");
        gr1_model::torch::write_torch(&small_path, Some("state_dict"), &small).map_err(text)?;
        for p in [small_path, gr1_testkit::tiny("model.pt")] {
            let bytes = read(&p)?;
            self.members.push(mutate::unzip(&bytes));
            self.seeds.push(bytes);
        }
        self.path = work.join("model.pt");
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        // The official checkpoint (7 MB) one time in eight.
        let k = if rng.below(8) == 0 { 1 } else { 0 };
        mutate::zip_members(rng, &self.members[k], &|rng, name, bytes| {
            if name.ends_with("data.pkl") {
                mutate::pickle(rng, bytes)
            } else {
                let mut v = bytes.to_vec();
                if rng.chance(0.5) {
                    let cut = rng.below(v.len() + 1);
                    v.truncate(cut);
                } else {
                    havoc(rng, &mut v, &[], bytes.len() + 4096);
                }
                v
            }
        })
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        write(&self.path, input)?;
        gr1_model::sources::read_tensors(&self.path, &["state_dict"]).map_err(text)?;
        Ok(())
    }
}

/// safetensors files, as weights (`gr1 convert`, then built into the tiny model) and as
/// `gr1 predict` inputs.
#[derive(Default)]
pub struct Safetensors {
    seeds: Vec<Vec<u8>>,
    path: PathBuf,
}

impl Target for Safetensors {
    fn name(&self) -> &'static str {
        "safetensors"
    }
    fn about(&self) -> &'static str {
        "a safetensors file as weights (load_snapshot, build_model) or as predict inputs \
         (read_input_tensors, inputs_from_tensors)"
    }
    fn setup(&mut self, work: &Path) -> Result<(), String> {
        for f in ["model.safetensors", "inputs.safetensors"] {
            self.seeds.push(read(&gr1_testkit::tiny(f))?);
        }
        self.path = work.join("fuzz.safetensors");
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        let seed = rng.pick(&self.seeds).clone();
        mutate::safetensors(rng, &seed)
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        write(&self.path, input)?;
        let cfg = gr1_model::Gr1Config::tiny();
        let dev = Device::Cpu;
        let tensors = gr1_model::io::read_input_tensors(&self.path, &dev).map_err(text)?;
        if tensors.contains_key("rgb") {
            gr1_model::io::inputs_from_tensors("fuzz", tensors, &cfg).map_err(text)?;
            return Ok(());
        }
        let a = gr1_model::sources::load_snapshot(&self.path).map_err(text)?;
        let store = gr1_model::WeightStore::from_tensors("fuzz", a.tensors.into_iter().collect());
        gr1_model::build_model(&cfg, &store, &dev, gr1_model::Kernels::FAST).map_err(text)?;
        Ok(())
    }
}

/// MCAP robot logs, opened and every frame decoded.
#[derive(Default)]
pub struct Mcap {
    seeds: Vec<Vec<u8>>,
    path: PathBuf,
}

impl Target for Mcap {
    fn name(&self) -> &'static str {
        "mcap"
    }
    fn about(&self) -> &'static str {
        "an MCAP robot log (gr1_data::mcap_log::RobotLogs::open, read_frame of every frame)"
    }
    fn setup(&mut self, work: &Path) -> Result<(), String> {
        // Four frames of the CALVIN fixture, written by gr1's writer (zstd chunks), and the
        // same messages unchunked, so that mutations reach the records themselves.
        let split =
            gr1_data::calvin::CalvinSplit::open(&fixture("calvin/training")).map_err(text)?;
        let (s, _) = split.episodes[0];
        let frames = (s..s + 4)
            .map(|f| {
                Ok(gr1_data::mcap_log::LogFrame {
                    time_ns: (f - s) * 33_333_333,
                    frame: split.read_frame(f).map_err(text)?,
                })
            })
            .collect::<Result<Vec<_>, String>>()?;
        let ann = vec![(
            0,
            99_999_999,
            "open the drawer".into(),
            "open_drawer".into(),
        )];
        let chunked = work.join("chunked.mcap");
        gr1_data::mcap_log::write_episode(&chunked, &frames, &ann).map_err(text)?;
        let chunked = read(&chunked)?;
        self.seeds = vec![unchunked(&chunked)?, chunked];
        self.path = work.join("log.mcap");
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        if rng.chance(0.15) {
            return raw(rng, &self.seeds);
        }
        let seed = if rng.chance(0.7) {
            &self.seeds[0]
        } else {
            &self.seeds[1]
        };
        mutate::mcap(rng, seed)
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        use gr1_data::source::FrameSource as _;
        write(&self.path, input)?;
        let logs = gr1_data::mcap_log::RobotLogs::open(&self.path, 20_000_000).map_err(text)?;
        for i in 0..logs.num_frames().min(16) {
            logs.read_frame(i).map_err(text)?;
        }
        Ok(())
    }
}

/// The messages of an MCAP file rewritten without chunks or compression.
fn unchunked(bytes: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile("gr1")
            .compression(None)
            .use_chunks(false)
            .create(&mut out)
            .map_err(text)?;
        let mut channels = BTreeMap::new();
        for m in mcap::MessageStream::new(bytes).map_err(text)? {
            let m = m.map_err(text)?;
            let id = match channels.get(&m.channel.id) {
                Some(&id) => id,
                None => {
                    let schema = match &m.channel.schema {
                        Some(s) => w.add_schema(&s.name, &s.encoding, &s.data).map_err(text)?,
                        None => 0,
                    };
                    let id = w
                        .add_channel(
                            schema,
                            &m.channel.topic,
                            &m.channel.message_encoding,
                            &m.channel.metadata,
                        )
                        .map_err(text)?;
                    channels.insert(m.channel.id, id);
                    id
                }
            };
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: m.sequence,
                    log_time: m.log_time,
                    publish_time: m.publish_time,
                },
                &m.data,
            )
            .map_err(text)?;
        }
        w.finish().map_err(text)?;
    }
    Ok(out.into_inner())
}

/// An Ego4D-style clip folder with one file replaced: the manifest, the narrations, or a
/// frame image.
#[derive(Default)]
pub struct Clips {
    folder: Folder,
}

impl Target for Clips {
    fn name(&self) -> &'static str {
        "clips"
    }
    fn about(&self) -> &'static str {
        "a clip folder with manifest.jsonl, narration.json or a frame replaced \
         (ClipDataset::open, load_window, clips_from_narrations)"
    }
    fn setup(&mut self, work: &Path) -> Result<(), String> {
        let root = work.join("clips");
        copy_dir(&fixture("ego4d"), &root)?;
        let names = [
            "manifest.jsonl",
            "narration.json",
            "frames/vid_a_00000/000000.png",
        ];
        self.folder = Folder::new(root, names.map(String::from))?;
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.folder.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        self.folder.mutate(rng, |rng, name, bytes| {
            if name.ends_with(".png") {
                havoc_copy(rng, bytes)
            } else {
                mutate::json_text(
                    rng,
                    &String::from_utf8_lossy(bytes),
                    name.ends_with(".jsonl"),
                )
            }
        })
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        self.folder.run(input, |root| {
            let narr = root.join("narration.json");
            gr1_data::ego4d::clips_from_narrations(&narr, 3.0, 3.0, Some(20)).map_err(text)?;
            let (clips, _) = gr1_data::ego4d::ClipDataset::open(root, false).map_err(text)?;
            for c in 0..clips.clips.len().min(2) {
                clips.load_window(c, 0, 3, 1, 32).map_err(text)?;
            }
            Ok(())
        })
    }
}

/// A LeRobot v3.0 dataset with parquet images (no ffmpeg in the loop) with one file replaced:
/// info.json, stats.json, the task, episode or data table.
#[derive(Default)]
pub struct LeRobot {
    folder: Folder,
}

impl Target for LeRobot {
    fn name(&self) -> &'static str {
        "lerobot"
    }
    fn about(&self) -> &'static str {
        "a LeRobot v3.0 dataset with info.json, stats.json or a parquet table replaced \
         (LeRobotDataset::open, windows, WindowSource::load_batch)"
    }
    fn setup(&mut self, work: &Path) -> Result<(), String> {
        let root = work.join("lerobot");
        copy_dir(&fixture("lerobot/v30_images"), &root)?;
        let names = [
            "meta/info.json",
            "meta/stats.json",
            "meta/tasks.parquet",
            "meta/episodes/chunk-000/file-000.parquet",
            "data/chunk-000/file-000.parquet",
        ];
        self.folder = Folder::new(root, names.map(String::from))?;
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.folder.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        self.folder.mutate(rng, |rng, name, bytes| {
            if name.ends_with(".json") {
                mutate::json_text(rng, &String::from_utf8_lossy(bytes), false)
            } else {
                havoc_copy(rng, bytes)
            }
        })
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        use gr1_data::loader::SampleSource as _;
        self.folder.run(input, |root| {
            let ds = gr1_data::lerobot::LeRobotDataset::open(root, None).map_err(text)?;
            let src = first_and_last_windows(Box::new(ds), 32);
            let items: Vec<(usize, u64)> = (0..src.len()).map(|k| (k, 0)).collect();
            for r in src.load_batch(&items) {
                r.map_err(text)?;
            }
            Ok(())
        })
    }
}

/// openpi wire messages, as the server reads them: limits, decode, the observation schema,
/// then the images pre-processed.
#[derive(Default)]
pub struct Wire {
    values: Vec<rmpv::Value>,
    seeds: Vec<Vec<u8>>,
}

impl Target for Wire {
    fn name(&self) -> &'static str {
        "wire"
    }
    fn about(&self) -> &'static str {
        "one openpi msgpack request (check_limits, from_bytes_within, parse_request, \
         preprocess_u8_hwc)"
    }
    fn setup(&mut self, _: &Path) -> Result<(), String> {
        let img = |side: usize| gr1_policy::Image {
            height: side,
            width: side,
            pixels: (0..side * side * 3).map(|i| (i * 7 % 256) as u8).collect(),
        };
        let state: Vec<f32> = (0..15).map(|i| i as f32 * 0.1).collect();
        self.values = vec![
            gr1_policy::client::observation(&img(16), Some(&img(8)), &state, "open it", true),
            gr1_policy::client::observation(&img(24), None, &state[..7], "lift the block", false),
        ];
        self.seeds = self.values.iter().map(mutate::msgpack_bytes).collect();
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        if rng.chance(0.2) {
            return raw(rng, &self.seeds);
        }
        let mut v = rng.pick(&self.values).clone();
        for _ in 0..1 + rng.below(3) {
            mutate::msgpack_value(rng, &mut v);
        }
        mutate::msgpack_bytes(&v)
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        let limits = gr1_policy::wire::WireLimits::default();
        let v = gr1_policy::wire::from_bytes_within(input, &limits).map_err(text)?;
        let req = gr1_policy::server::parse_request(&v, None).map_err(text)?;
        for img in
            std::iter::once(&req.observation.rgb_static).chain(req.observation.rgb_gripper.as_ref())
        {
            gr1_preprocess::image::preprocess_u8_hwc(
                &img.pixels,
                img.height,
                img.width,
                32,
                &Device::Cpu,
            )
            .map_err(text)?;
        }
        Ok(())
    }
}

/// A target that fails on purpose, one way per input byte: 0 reads fine, 1 panics, 2
/// allocates 4 GiB, 3 recurses without end, 4 sleeps for a minute. The harness's own test
/// runs it to show that each kind of failure is caught, classified and saved.
#[derive(Default)]
pub struct Canary {
    seeds: Vec<Vec<u8>>,
}

fn recurse(n: u64) -> u64 {
    let frame = std::hint::black_box([n; 64]);
    if n == 0 {
        0
    } else {
        recurse(n - 1).wrapping_add(frame[7])
    }
}

impl Target for Canary {
    fn name(&self) -> &'static str {
        "canary"
    }
    fn about(&self) -> &'static str {
        "fails on purpose: 1 panics, 2 allocates 4 GiB, 3 overflows the stack, 4 hangs"
    }
    fn setup(&mut self, _: &Path) -> Result<(), String> {
        self.seeds = vec![vec![0]];
        Ok(())
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn mutate(&self, rng: &mut Rng) -> Vec<u8> {
        vec![rng.below(5) as u8]
    }
    fn run(&self, input: &[u8]) -> Result<(), String> {
        match input.first().copied().unwrap_or(0) % 5 {
            1 => panic!("the canary panics"),
            2 => {
                let v = vec![1u8; std::hint::black_box(4usize << 30)];
                std::hint::black_box(&v);
            }
            3 => {
                std::hint::black_box(recurse(std::hint::black_box(u64::MAX)));
            }
            4 => std::thread::sleep(std::time::Duration::from_secs(60)),
            _ => {}
        }
        Ok(())
    }
}
