//! `gr1 serve`: GR-1 behind a WebSocket speaking openpi's protocol.
//!
//! Physical-Intelligence/openpi `src/openpi/serving/websocket_policy_server.py`: on connect the
//! server sends one binary frame, the msgpack of a metadata dict; then each binary frame from the
//! client is a msgpack observation dict and is answered by a binary frame with the reply dict
//! (`actions`, `server_timing`, `policy_timing`). `GET /healthz` answers `200 OK`. Errors are
//! sent as a text frame (openpi's client raises on a text frame). Unlike openpi, a bad request
//! (malformed msgpack, a missing field, a wrong image shape) leaves the session open, so a robot
//! can correct itself; only a frame over the size limit closes the connection (code 1009).
//!
//! One [`Gr1Policy`] per connection (its own history), all sharing one model; a closed
//! connection drops its session. Observation keys ([`Request`]):
//!
//! | key | type | meaning |
//! | --- | --- | --- |
//! | `observation/image` | uint8 array `H x W x 3` | static camera (CALVIN `rgb_static`) |
//! | `observation/wrist_image` | uint8 array `H x W x 3` | gripper camera (CALVIN `rgb_gripper`) |
//! | `observation/state` | float array of 7 (arm 6 + gripper) or 15 (CALVIN `robot_obs`) | robot state |
//! | `prompt` | str | the instruction; a new prompt starts a new subtask |
//! | `reset` | bool, optional | start a new subtask (clear the history) even with the same prompt |
//!
//! Reply: `actions` f32 `[1, 7]` (6 relative arm values + gripper ±1), `gripper_logit` f32 `[1]`,
//! `server_timing {infer_ms, prev_total_ms}`, `policy_timing {infer_ms, preprocess_ms}`.
//!
//! With [`ServerConfig::known`], each new prompt is read as the nearest known phrasing
//! ([`crate::known`]); the server logs each prompt it reads as another phrasing, once, and the
//! metadata's `known_instructions` counts the phrasings (0 without).

use std::io::{Read as _, Write as _};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gr1_encoders::ClipTokenizer;
use gr1_model::Gr1;
use rmpv::Value;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::Message;

use crate::known::KnownInstructions;
use crate::policy::{Action, Gr1Policy, Image, InferenceMode, Observation};
use crate::wire::{self, get, ndarray, WireError, WireLimits};

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// How each session computes a step.
    pub mode: InferenceMode,
    /// Largest accepted message, bytes (a 224 x 224 x 3 frame is 150 KB).
    pub max_message_bytes: usize,
    /// Sessions served at once; further connections get an error frame and are closed.
    pub max_sessions: usize,
    /// Connections handled at once (sessions, handshakes in progress, health checks), each on
    /// its own thread; beyond it a connection is answered `503` at once, with no thread.
    pub max_connections: usize,
    /// How long a client may take to send its HTTP request head (the handshake).
    pub handshake_timeout: Duration,
    /// How long a session may stay silent before the server closes it.
    pub idle_timeout: Duration,
    /// What one message may hold, checked before it is decoded.
    pub limits: WireLimits,
    /// The units of `observation/state` and `actions` when they are a dataset's rather than
    /// CALVIN's (a model fine-tuned on a LeRobot dataset); None: CALVIN's.
    pub units: Option<Arc<dyn StateUnits>>,
    /// Read each prompt as the nearest of these phrasings ([`crate::known`]); None: as sent.
    pub known: Option<Arc<KnownInstructions>>,
}

/// A robot's own state and action vectors, converted to and from the model's: the arm state
/// it reads, and the action it predicts (arm values and a ±1 gripper).
pub trait StateUnits: std::fmt::Debug + Send + Sync {
    /// The model's arm state and gripper state (±1) of the robot's state vector.
    fn observe(&self, state: &[f32]) -> Result<(Vec<f32>, f32), String>;
    /// The robot's action vector for the model's `action`, at the robot's `state`.
    fn act(&self, action: &Action, state: &[f32]) -> Vec<f32>;
    /// Values in the robot's action vector.
    fn action_dim(&self) -> usize;
    /// What the units are, for the metadata frame (e.g. `lerobot:<dataset>`).
    fn describe(&self) -> String;
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            mode: InferenceMode::Cached,
            max_message_bytes: 16 << 20,
            max_sessions: 64,
            max_connections: 96,
            handshake_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            limits: WireLimits::default(),
            units: None,
            known: None,
        }
    }
}

/// The shared state of a running server.
pub struct PolicyServer {
    model: Arc<Gr1>,
    tokenizer: Arc<ClipTokenizer>,
    config: ServerConfig,
    sessions: AtomicUsize,
    connections: AtomicUsize,
    /// Prompts already reported as read as a known phrasing (each is logged once).
    snapped: std::sync::Mutex<std::collections::BTreeSet<String>>,
}

/// One parsed request.
#[derive(Debug)]
pub struct Request {
    /// The observation.
    pub observation: Observation,
    /// The instruction.
    pub prompt: String,
    /// Explicit start of a subtask.
    pub reset: bool,
    /// `observation/state` as sent.
    pub state: Vec<f32>,
}

fn image(v: &Value, field: &'static str) -> Result<Image, WireError> {
    let arr = ndarray(v, field)?;
    if arr.dtype != "|u1" || arr.shape.len() != 3 || arr.shape[2] != 3 {
        return Err(WireError {
            field: field.into(),
            message: format!(
                "expected a uint8 H x W x 3 image, found {} of shape {:?}",
                arr.dtype, arr.shape
            ),
        });
    }
    Ok(Image {
        height: arr.shape[0],
        width: arr.shape[1],
        pixels: arr.data,
    })
}

/// Parses an observation dict of the documented schema; `units` reads `observation/state`
/// (None: CALVIN's 15-value `robot_obs` or 7 values, arm 6 and gripper).
pub fn parse_request(v: &Value, units: Option<&dyn StateUnits>) -> Result<Request, WireError> {
    let missing = |field: &str| WireError {
        field: field.into(),
        message: "missing".into(),
    };
    if !matches!(v, Value::Map(_)) {
        return Err(WireError {
            field: "<message>".into(),
            message: "expected a msgpack map of observation fields".into(),
        });
    }
    let rgb_static = image(
        get(v, "observation/image").ok_or_else(|| missing("observation/image"))?,
        "observation/image",
    )?;
    let rgb_gripper = get(v, "observation/wrist_image")
        .map(|w| image(w, "observation/wrist_image"))
        .transpose()?;
    let state = ndarray(
        get(v, "observation/state").ok_or_else(|| missing("observation/state"))?,
        "observation/state",
    )?
    .to_f32("observation/state")?;
    let (arm, gripper) = match units {
        Some(u) => u.observe(&state),
        None => Observation::state_from_slice(&state).map_err(|e| e.to_string()),
    }
    .map_err(|message| WireError {
        field: "observation/state".into(),
        message,
    })?;
    let prompt = match get(v, "prompt") {
        Some(Value::String(s)) => s.as_str().unwrap_or_default().to_string(),
        Some(_) => {
            return Err(WireError {
                field: "prompt".into(),
                message: "expected a string".into(),
            })
        }
        None => return Err(missing("prompt")),
    };
    let reset = get(v, "reset").and_then(Value::as_bool).unwrap_or(false);
    Ok(Request {
        observation: Observation {
            rgb_static,
            rgb_gripper,
            arm,
            gripper,
        },
        prompt,
        reset,
        state,
    })
}

impl PolicyServer {
    /// A server over a model and tokenizer.
    pub fn new(model: Arc<Gr1>, tokenizer: Arc<ClipTokenizer>, config: ServerConfig) -> Arc<Self> {
        Arc::new(Self {
            model,
            tokenizer,
            config,
            sessions: AtomicUsize::new(0),
            connections: AtomicUsize::new(0),
            snapped: Default::default(),
        })
    }

    /// The metadata frame sent on connect.
    pub fn metadata(&self) -> Value {
        let cfg = self.model.config();
        Value::Map(vec![
            ("policy".into(), "gr1".into()),
            ("seq_len".into(), Value::from(cfg.seq_len as u64)),
            (
                "action_dim".into(),
                Value::from(self.config.units.as_ref().map_or(7, |u| u.action_dim()) as u64),
            ),
            (
                "units".into(),
                self.config
                    .units
                    .as_ref()
                    .map_or("calvin".to_string(), |u| u.describe())
                    .into(),
            ),
            ("action_horizon".into(), Value::from(1u64)),
            (
                "known_instructions".into(),
                Value::from(self.config.known.as_ref().map_or(0, |k| k.texts().len()) as u64),
            ),
            ("image_size".into(), Value::from(cfg.mae.img_size as u64)),
            ("use_wrist_image".into(), Value::from(cfg.use_hand_rgb)),
            (
                "inference".into(),
                match self.config.mode {
                    InferenceMode::Cached => "cached",
                    InferenceMode::Uncached => "uncached",
                }
                .into(),
            ),
            (
                "observation_keys".into(),
                Value::Array(
                    [
                        "observation/image",
                        "observation/wrist_image",
                        "observation/state",
                        "prompt",
                        "reset",
                    ]
                    .iter()
                    .map(|&k| k.into())
                    .collect(),
                ),
            ),
        ])
    }

    /// Sessions open now.
    pub fn open_sessions(&self) -> usize {
        self.sessions.load(Ordering::SeqCst)
    }

    /// Connections handled now (sessions, handshakes, health checks).
    pub fn open_connections(&self) -> usize {
        self.connections.load(Ordering::SeqCst)
    }

    /// Accepts connections forever, one thread per connection up to `max_connections`; a
    /// connection beyond that is answered `503 Service Unavailable` on the accepting thread.
    pub fn serve(self: &Arc<Self>, listener: TcpListener) -> std::io::Result<()> {
        for stream in listener.incoming() {
            let mut stream = match stream {
                Ok(s) => s,
                Err(_) => continue,
            };
            let open = self.connections.fetch_add(1, Ordering::SeqCst) + 1;
            let guard = CountGuard(Arc::clone(self), Counter::Connections);
            if open > self.config.max_connections {
                stream.set_write_timeout(Some(Duration::from_secs(1))).ok();
                stream
                    .write_all(&http_response("503 Service Unavailable", "server busy\n"))
                    .ok();
                drop(guard);
                continue;
            }
            std::thread::spawn(move || {
                guard.0.connection(stream);
                drop(guard);
            });
        }
        Ok(())
    }

    /// Serves on a background thread; returns the bound address.
    pub fn spawn(self: &Arc<Self>, addr: &str) -> std::io::Result<std::net::SocketAddr> {
        let listener = TcpListener::bind(addr)?;
        let local = listener.local_addr()?;
        let server = Arc::clone(self);
        std::thread::spawn(move || server.serve(listener));
        Ok(local)
    }

    fn connection(&self, mut stream: TcpStream) {
        stream.set_nodelay(true).ok();
        let deadline = Instant::now() + self.config.handshake_timeout;
        stream
            .set_write_timeout(Some(self.config.handshake_timeout))
            .ok();
        let head = match request_head(&stream, deadline) {
            Some(h) => h,
            None => {
                stream
                    .write_all(&http_response(
                        "408 Request Timeout",
                        "no request head in time\n",
                    ))
                    .ok();
                return;
            }
        };
        let lower = head.to_ascii_lowercase();
        let upgrade = lower.contains("upgrade: websocket");
        if lower.starts_with("get /healthz") && !upgrade {
            // The request head has been peeked, not read: consume it before answering.
            let mut sink = vec![0u8; head.len()];
            stream.read_exact(&mut sink).ok();
            stream.write_all(&http_response("200 OK", "OK")).ok();
            return;
        }
        if !upgrade {
            let mut sink = vec![0u8; head.len()];
            stream.read_exact(&mut sink).ok();
            let body = "gr1 serve speaks openpi's WebSocket protocol: connect with a WebSocket \
                        client (GET /healthz answers 200)\n";
            stream
                .write_all(&http_response("426 Upgrade Required", body))
                .ok();
            return;
        }
        // The handshake itself within what is left of the deadline.
        let left = deadline.saturating_duration_since(Instant::now());
        stream
            .set_read_timeout(Some(left.max(Duration::from_millis(1))))
            .ok();
        let ws_config = WebSocketConfig::default()
            .max_message_size(Some(self.config.max_message_bytes))
            .max_frame_size(Some(self.config.max_message_bytes));
        let mut ws = match tungstenite::accept_with_config(stream, Some(ws_config)) {
            Ok(ws) => ws,
            Err(_) => return,
        };
        let idle = self.config.idle_timeout;
        ws.get_ref().set_read_timeout(Some(idle)).ok();
        ws.get_ref().set_write_timeout(Some(idle)).ok();
        let open = self.sessions.fetch_add(1, Ordering::SeqCst) + 1;
        let _guard = SessionGuard(&self.sessions);
        if open > self.config.max_sessions {
            let msg = format!(
                "server busy: {} sessions already open",
                self.config.max_sessions
            );
            ws.send(Message::text(msg)).ok();
            ws.close(None).ok();
            return;
        }
        if ws
            .send(Message::binary(wire::to_bytes(&self.metadata())))
            .is_err()
        {
            return;
        }
        let mut policy = Gr1Policy::new(
            Arc::clone(&self.model),
            Arc::clone(&self.tokenizer),
            self.config.mode,
        );
        if let Some(k) = &self.config.known {
            policy = policy.with_known_instructions(Arc::clone(k));
        }
        let mut prev_total_ms = 0.0;
        loop {
            let msg = match ws.read() {
                Ok(m) => m,
                Err(tungstenite::Error::Capacity(e)) => {
                    ws.send(Message::text(format!("message rejected: {e}")))
                        .ok();
                    let frame = tungstenite::protocol::CloseFrame {
                        code: tungstenite::protocol::frame::coding::CloseCode::Size,
                        reason: "message too large".into(),
                    };
                    ws.close(Some(frame)).ok();
                    ws.flush().ok();
                    return;
                }
                Err(tungstenite::Error::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    let frame = tungstenite::protocol::CloseFrame {
                        code: tungstenite::protocol::frame::coding::CloseCode::Away,
                        reason: format!("idle for {} s", idle.as_secs()).into(),
                    };
                    ws.close(Some(frame)).ok();
                    ws.flush().ok();
                    return;
                }
                Err(_) => return, // closed or broken: the session ends here
            };
            let start = Instant::now();
            let reply = match msg {
                Message::Binary(bytes) => self.handle(&mut policy, &bytes, prev_total_ms),
                Message::Text(_) => Err("send observations as binary msgpack frames".to_string()),
                Message::Close(_) => return,
                _ => continue,
            };
            let sent = match reply {
                Ok(v) => ws.send(Message::binary(wire::to_bytes(&v))),
                Err(e) => ws.send(Message::text(format!("error: {e}"))),
            };
            if sent.is_err() {
                return;
            }
            prev_total_ms = start.elapsed().as_secs_f64() * 1e3;
        }
    }

    fn handle(
        &self,
        policy: &mut Gr1Policy,
        bytes: &[u8],
        prev_total_ms: f64,
    ) -> Result<Value, String> {
        let start = Instant::now();
        let value =
            wire::from_bytes_within(bytes, &self.config.limits).map_err(|e| e.to_string())?;
        let units = self.config.units.as_deref();
        let req = parse_request(&value, units).map_err(|e| e.to_string())?;
        if req.reset || policy.instruction() != Some(req.prompt.as_str()) {
            policy.reset(&req.prompt).map_err(|e| e.to_string())?;
            if let Some(snap) = policy.snapped().filter(|s| !s.exact) {
                let mut seen = self.snapped.lock().unwrap_or_else(|e| e.into_inner());
                if seen.insert(req.prompt.clone()) {
                    eprintln!(
                        "reading {:?} as the known {:?} (distance {:.3})",
                        req.prompt, snap.text, snap.distance
                    );
                }
            }
        }
        let action = policy.step(&req.observation).map_err(|e| e.to_string())?;
        let timing = policy.last_timing();
        let infer_ms = start.elapsed().as_secs_f64() * 1e3;
        Ok(Value::Map(vec![
            ("actions".into(), {
                let a = match units {
                    Some(u) => u.act(&action, &req.state),
                    None => action.to_vec(),
                };
                wire::f32_array(&[1, a.len()], &a)
            }),
            (
                "gripper_logit".into(),
                wire::f32_array(&[1], &[action.gripper_logit]),
            ),
            (
                "server_timing".into(),
                Value::Map(vec![
                    ("infer_ms".into(), Value::from(infer_ms)),
                    ("prev_total_ms".into(), Value::from(prev_total_ms)),
                ]),
            ),
            (
                "policy_timing".into(),
                Value::Map(vec![
                    ("infer_ms".into(), Value::from(timing.model_ms)),
                    ("preprocess_ms".into(), Value::from(timing.preprocess_ms)),
                ]),
            ),
        ]))
    }
}

struct SessionGuard<'a>(&'a AtomicUsize);

impl Drop for SessionGuard<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

enum Counter {
    Connections,
}

/// Decrements a server counter when the connection it counts ends.
struct CountGuard(Arc<PolicyServer>, Counter);

impl Drop for CountGuard {
    fn drop(&mut self) {
        match self.1 {
            Counter::Connections => self.0.connections.fetch_sub(1, Ordering::SeqCst),
        };
    }
}

/// A complete HTTP/1.1 response that closes the connection.
fn http_response(status: &str, body: &str) -> Vec<u8> {
    format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// The HTTP request head waiting on `stream` (peeked, not consumed), once its blank line is in,
/// or None when it is not complete by `deadline` or exceeds 8 KiB.
fn request_head(stream: &TcpStream, deadline: Instant) -> Option<String> {
    let mut buf = vec![0u8; 8192];
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return None;
        }
        stream.set_read_timeout(Some(left)).ok();
        let n = match stream.peek(&mut buf) {
            Ok(0) => return None,
            Ok(n) => n,
            Err(_) => return None,
        };
        if let Some(end) = buf[..n].windows(4).position(|w| w == b"\r\n\r\n") {
            return Some(String::from_utf8_lossy(&buf[..end + 4]).into_owned());
        }
        if n == buf.len() {
            return None;
        }
        // Part of the head is in: wait a little for the rest (peek returns at once now).
        std::thread::sleep(Duration::from_millis(2));
    }
}
