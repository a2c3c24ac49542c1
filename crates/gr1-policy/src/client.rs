//! A client for `gr1 serve` (or any openpi-protocol server): the Rust twin of openpi's
//! `WebsocketClientPolicy`, used by tests, the load benchmark and the simulator evaluation.

use std::net::TcpStream;

use rmpv::Value;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

use crate::policy::Image;
use crate::wire;

/// Errors of the client.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Transport failure.
    #[error("websocket: {0}")]
    Ws(#[from] Box<tungstenite::Error>),
    /// The server answered with an error (a text frame).
    #[error("server error: {0}")]
    Server(String),
    /// The reply does not have the documented form.
    #[error("bad reply: {0}")]
    Reply(String),
}

impl From<tungstenite::Error> for ClientError {
    fn from(e: tungstenite::Error) -> Self {
        Self::Ws(Box::new(e))
    }
}

/// A connected client.
pub struct PolicyClient {
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    metadata: Value,
}

impl PolicyClient {
    /// Connects to `ws://host:port` and reads the metadata frame.
    pub fn connect(url: &str) -> Result<Self, ClientError> {
        let (mut ws, _) = tungstenite::connect(url)?;
        let metadata = match ws.read()? {
            Message::Binary(b) => {
                wire::from_bytes(&b).map_err(|e| ClientError::Reply(e.to_string()))?
            }
            Message::Text(t) => return Err(ClientError::Server(t.to_string())),
            other => {
                return Err(ClientError::Reply(format!(
                    "expected the metadata frame, got {other:?}"
                )))
            }
        };
        Ok(Self { ws, metadata })
    }

    /// The server's metadata.
    pub fn metadata(&self) -> &Value {
        &self.metadata
    }

    /// Sends raw bytes as one binary frame and returns the raw reply (binary or text).
    pub fn send_raw(&mut self, bytes: Vec<u8>) -> Result<Message, ClientError> {
        self.ws.send(Message::binary(bytes))?;
        loop {
            match self.ws.read()? {
                m @ (Message::Binary(_) | Message::Text(_) | Message::Close(_)) => return Ok(m),
                _ => continue,
            }
        }
    }

    /// Sends an observation dict and returns the reply dict.
    pub fn infer(&mut self, obs: &Value) -> Result<Value, ClientError> {
        match self.send_raw(wire::to_bytes(obs))? {
            Message::Binary(b) => {
                wire::from_bytes(&b).map_err(|e| ClientError::Reply(e.to_string()))
            }
            Message::Text(t) => Err(ClientError::Server(t.to_string())),
            other => Err(ClientError::Reply(format!("unexpected {other:?}"))),
        }
    }

    /// Closes the connection.
    pub fn close(mut self) {
        self.ws.close(None).ok();
        while self.ws.read().is_ok() {}
    }
}

/// The observation dict of the documented schema.
pub fn observation(
    rgb: &Image,
    wrist: Option<&Image>,
    state: &[f32],
    prompt: &str,
    reset: bool,
) -> Value {
    let img = |i: &Image| wire::array("|u1", &[i.height, i.width, 3], i.pixels.clone());
    let mut items = vec![
        ("observation/image".into(), img(rgb)),
        (
            "observation/state".into(),
            wire::f32_array(&[state.len()], state),
        ),
        ("prompt".into(), prompt.into()),
        ("reset".into(), reset.into()),
    ];
    if let Some(w) = wrist {
        items.push(("observation/wrist_image".into(), img(w)));
    }
    Value::Map(items)
}

/// The 7 action values of a reply (CALVIN's units).
pub fn actions(reply: &Value) -> Result<[f32; 7], ClientError> {
    let v = action_vector(reply)?;
    if v.len() != 7 {
        return Err(ClientError::Reply(format!(
            "{} action values, expected 7",
            v.len()
        )));
    }
    Ok(std::array::from_fn(|i| v[i]))
}

/// The action vector of a reply (`actions` of shape `[1, n]`).
pub fn action_vector(reply: &Value) -> Result<Vec<f32>, ClientError> {
    let arr =
        wire::get(reply, "actions").ok_or_else(|| ClientError::Reply("no `actions`".into()))?;
    let a = wire::ndarray(arr, "actions").map_err(|e| ClientError::Reply(e.to_string()))?;
    let v = a
        .to_f32("actions")
        .map_err(|e| ClientError::Reply(e.to_string()))?;
    if a.shape.len() != 2 || a.shape[0] != 1 {
        return Err(ClientError::Reply(format!(
            "actions of shape {:?}, expected [1, n]",
            a.shape
        )));
    }
    Ok(v)
}
