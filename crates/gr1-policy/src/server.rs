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

use std::io::{Read as _, Write as _};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;

use gr1_encoders::ClipTokenizer;
use gr1_model::Gr1;
use rmpv::Value;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::Message;

use crate::policy::{Gr1Policy, Image, InferenceMode, Observation};
use crate::wire::{self, get, ndarray, WireError};

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// How each session computes a step.
    pub mode: InferenceMode,
    /// Largest accepted message, bytes (a 224 x 224 x 3 frame is 150 KB).
    pub max_message_bytes: usize,
    /// Sessions served at once; further connections get an error frame and are closed.
    pub max_sessions: usize,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            mode: InferenceMode::Cached,
            max_message_bytes: 16 << 20,
            max_sessions: 64,
        }
    }
}

/// The shared state of a running server.
pub struct PolicyServer {
    model: Arc<Gr1>,
    tokenizer: Arc<ClipTokenizer>,
    config: ServerConfig,
    sessions: AtomicUsize,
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

/// Parses an observation dict of the documented schema.
pub fn parse_request(v: &Value) -> Result<Request, WireError> {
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
    let (arm, gripper) = Observation::state_from_slice(&state).map_err(|e| WireError {
        field: "observation/state".into(),
        message: e.to_string(),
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
        })
    }

    /// The metadata frame sent on connect.
    pub fn metadata(&self) -> Value {
        let cfg = self.model.config();
        Value::Map(vec![
            ("policy".into(), "gr1".into()),
            ("seq_len".into(), Value::from(cfg.seq_len as u64)),
            ("action_dim".into(), Value::from(7u64)),
            ("action_horizon".into(), Value::from(1u64)),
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

    /// Accepts connections forever, one thread per connection.
    pub fn serve(self: &Arc<Self>, listener: TcpListener) -> std::io::Result<()> {
        for stream in listener.incoming() {
            let stream = match stream {
                Ok(s) => s,
                Err(_) => continue,
            };
            let server = Arc::clone(self);
            std::thread::spawn(move || server.connection(stream));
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
        if is_health_check(&stream) {
            // Consume the request head before answering, so the client sees a clean reply.
            let mut head = Vec::new();
            let mut byte = [0u8; 1];
            while head.len() < 8192 && !head.ends_with(b"\r\n\r\n") {
                match stream.read(&mut byte) {
                    Ok(1) => head.push(byte[0]),
                    _ => break,
                }
            }
            stream
                .write_all(b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 2\r\nConnection: close\r\n\r\nOK")
                .ok();
            return;
        }
        let ws_config = WebSocketConfig::default()
            .max_message_size(Some(self.config.max_message_bytes))
            .max_frame_size(Some(self.config.max_message_bytes));
        let mut ws = match tungstenite::accept_with_config(stream, Some(ws_config)) {
            Ok(ws) => ws,
            Err(_) => return,
        };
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
        let value = wire::from_bytes(bytes).map_err(|e| e.to_string())?;
        let req = parse_request(&value).map_err(|e| e.to_string())?;
        if req.reset || policy.instruction() != Some(req.prompt.as_str()) {
            policy.reset(&req.prompt).map_err(|e| e.to_string())?;
        }
        let action = policy.step(&req.observation).map_err(|e| e.to_string())?;
        let timing = policy.last_timing();
        let infer_ms = start.elapsed().as_secs_f64() * 1e3;
        Ok(Value::Map(vec![
            ("actions".into(), wire::f32_array(&[1, 7], &action.to_vec())),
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

/// Whether the request waiting on `stream` is a plain `GET /healthz` (not a WebSocket upgrade).
fn is_health_check(stream: &TcpStream) -> bool {
    let mut buf = [0u8; 1024];
    stream
        .set_read_timeout(Some(std::time::Duration::from_secs(5)))
        .ok();
    let mut seen = 0;
    // Wait until the request line is in.
    for _ in 0..50 {
        match stream.peek(&mut buf) {
            Ok(n) if n > seen => seen = n,
            Ok(_) | Err(_) => {}
        }
        if buf[..seen].windows(2).any(|w| w == b"\r\n") || seen == buf.len() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    stream.set_read_timeout(None).ok();
    let head = String::from_utf8_lossy(&buf[..seen]).to_ascii_lowercase();
    head.starts_with("get /healthz") && !head.contains("upgrade: websocket")
}
