//! `gr1 serve`: a model folder behind an openpi-compatible WebSocket server.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, Result};
use gr1_data::lerobot::ActionUnits;
use gr1_policy::server::StateUnits;
use gr1_policy::{Action, InferenceMode, PolicyServer, ServerConfig};

/// A LeRobot dataset's state and action vectors (`lerobot.json` of a model fine-tuned on it).
#[derive(Debug)]
struct LeRobotUnits(ActionUnits);

impl StateUnits for LeRobotUnits {
    fn observe(&self, state: &[f32]) -> Result<(Vec<f32>, f32), String> {
        self.0.observe(state)
    }
    fn act(&self, action: &Action, state: &[f32]) -> Vec<f32> {
        self.0
            .action(&action.arm, action.gripper, state)
            .into_iter()
            .map(|v| v as f32)
            .collect()
    }
    fn action_dim(&self) -> usize {
        self.0.action_width
    }
    fn describe(&self) -> String {
        let m = &self.0.mapping;
        format!(
            "lerobot: state {} ({} values), actions {} ({} values)",
            m.state, self.0.state_width, m.action, self.0.action_width
        )
    }
}

/// The units of the model folder `dir`: a LeRobot dataset's when it has `lerobot.json`.
fn units_of(dir: &std::path::Path) -> Result<Option<Arc<dyn StateUnits>>> {
    let p = dir.join("lerobot.json");
    if !p.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let units: ActionUnits = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a LeRobot units file", p.display()))?;
    Ok(Some(Arc::new(LeRobotUnits(units))))
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A model folder (`gr1 convert` or a training checkpoint).
    #[arg(long)]
    model: PathBuf,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port to listen on (openpi's default is 8000).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Recompute every image of the window at every step, as the official evaluation does,
    /// instead of caching per-frame encoder outputs.
    #[arg(long)]
    uncached: bool,
    /// Largest accepted message in MiB.
    #[arg(long, default_value_t = 16)]
    max_message_mib: usize,
    /// Sessions served at once.
    #[arg(long, default_value_t = 64)]
    max_sessions: usize,
    /// Connections handled at once (sessions, handshakes, health checks); beyond it a
    /// connection gets `503` without a thread. At least --max-sessions.
    #[arg(long, default_value_t = 96)]
    max_connections: usize,
    /// Seconds a client may take to send its request head (the WebSocket handshake).
    #[arg(long, default_value_t = 10)]
    handshake_timeout_s: u64,
    /// Seconds a session may stay silent before it is closed and its slot freed.
    #[arg(long, default_value_t = 60)]
    idle_timeout_s: u64,
    /// Read each prompt as the nearest of these training phrasings, in the model's own
    /// language-token space: a JSON list, or task name to list (`instructions.json` of a
    /// `gr1 finetune` checkpoint). For a small text tower that does not carry new phrasings.
    #[arg(long)]
    known_instructions: Option<PathBuf>,
    #[command(flatten)]
    speed: super::SpeedArgs,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let kernels = args.speed.kernels()?;
    let (model, _) = gr1_model::load_model_dir(&args.model, &args.speed.device()?, kernels)?;
    let tokenizer = gr1_model::sources::load_tokenizer(&super::hub_options());
    let config = ServerConfig {
        mode: if args.uncached {
            InferenceMode::Uncached
        } else {
            InferenceMode::Cached
        },
        max_message_bytes: args.max_message_mib << 20,
        max_sessions: args.max_sessions,
        max_connections: args.max_connections.max(args.max_sessions),
        handshake_timeout: std::time::Duration::from_secs(args.handshake_timeout_s.max(1)),
        idle_timeout: std::time::Duration::from_secs(args.idle_timeout_s.max(1)),
        units: units_of(&args.model)?,
        known: match &args.known_instructions {
            Some(p) => {
                let texts =
                    gr1_policy::known::read_known_instructions(p).map_err(anyhow::Error::msg)?;
                let known = gr1_policy::KnownInstructions::new(&model, &tokenizer, texts)
                    .with_context(|| format!("--known-instructions {}", p.display()))?;
                eprintln!(
                    "reading prompts as the nearest of {} known phrasings ({})",
                    known.texts().len(),
                    p.display()
                );
                Some(Arc::new(known))
            }
            None => None,
        },
        ..ServerConfig::default()
    };
    if let Some(u) = &config.units {
        eprintln!(
            "observation/state and actions in the dataset's units: {}",
            u.describe()
        );
    }
    let server = PolicyServer::new(Arc::new(model), Arc::new(tokenizer), config);
    let addr = format!("{}:{}", args.host, args.port);
    let listener =
        std::net::TcpListener::bind(&addr).with_context(|| format!("cannot listen on {addr}"))?;
    eprintln!(
        "gr1 serve: {} on ws://{} (GET /healthz for health; {} inference)",
        args.model.display(),
        listener.local_addr()?,
        if args.uncached { "uncached" } else { "cached" }
    );
    server.serve(listener)?;
    Ok(ExitCode::SUCCESS)
}
