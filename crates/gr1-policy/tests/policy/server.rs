//! `gr1 serve` over loopback: two clients interleaved, robustness to bad requests, /healthz,
//! the Python (openpi-style) client, and a bounded load test.

use std::io::{Read as _, Write as _};
use std::process::Command;
use std::sync::Arc;

use crate::common::*;
use gr1_policy::client::{actions, observation as obs_value};
use gr1_policy::{InferenceMode, PolicyClient, PolicyServer, ServerConfig};
use tungstenite::Message;

fn start(config: ServerConfig) -> (String, Arc<PolicyServer>) {
    let server = PolicyServer::new(model(), tokenizer(), config);
    let addr = server.spawn("127.0.0.1:0").unwrap();
    (format!("ws://{addr}"), server)
}

fn request(step: usize, salt: usize, prompt: &str) -> rmpv::Value {
    let o = observation(step, salt);
    obs_value(
        &o.rgb_static,
        o.rgb_gripper.as_ref(),
        &robot_obs(step),
        prompt,
        step == 0,
    )
}

#[test]
fn two_clients_interleaved_get_the_library_actions() {
    let (url, server) = start(ServerConfig::default());
    let model = model();
    let prompts = ["open the drawer", "lift the red block from the table"];
    let mut clients: Vec<_> = prompts
        .iter()
        .map(|_| PolicyClient::connect(&url).unwrap())
        .collect();
    let mut local: Vec<_> = prompts
        .iter()
        .map(|_| policy(&model, InferenceMode::Cached))
        .collect();
    assert_eq!(rmpv_str(clients[0].metadata(), "policy"), "gr1");
    for (p, prompt) in local.iter_mut().zip(prompts) {
        p.reset(prompt).unwrap();
    }
    for step in 0..12 {
        for (i, prompt) in prompts.iter().enumerate() {
            let got = actions(&clients[i].infer(&request(step, i, prompt)).unwrap()).unwrap();
            let want = local[i].step(&observation(step, i)).unwrap().to_vec();
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-5,
                    "client {i} step {step}: {got:?} vs {want:?}"
                );
            }
        }
    }
    assert_eq!(server.open_sessions(), 2);
    for c in clients {
        c.close();
    }
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert_eq!(
        server.open_sessions(),
        0,
        "closed connections free their sessions"
    );
}

fn rmpv_str(v: &rmpv::Value, key: &str) -> String {
    gr1_policy::wire::get(v, key)
        .and_then(|v| v.as_str())
        .unwrap_or_default()
        .to_string()
}

#[test]
fn bad_requests_get_error_frames_and_the_server_keeps_serving() {
    let (url, _server) = start(ServerConfig {
        max_message_bytes: 1 << 20,
        ..ServerConfig::default()
    });
    let mut good = PolicyClient::connect(&url).unwrap();
    let mut bad = PolicyClient::connect(&url).unwrap();
    let text = |m: Message| match m {
        Message::Text(t) => t.to_string(),
        other => panic!("expected an error text frame, got {other:?}"),
    };
    let e = text(bad.send_raw(vec![0x92, 0x01]).unwrap()); // an array of 2 with 1 element
    assert!(e.contains("not msgpack"), "{e}");
    // A wrong image shape.
    let mut wrong = request(0, 0, "open the drawer");
    if let rmpv::Value::Map(items) = &mut wrong {
        items[0].1 = gr1_policy::wire::array("|u1", &[10, 10, 4], vec![0; 400]);
    }
    let e = text(bad.send_raw(gr1_policy::wire::to_bytes(&wrong)).unwrap());
    assert!(
        e.contains("`observation/image`: expected a uint8 H x W x 3 image"),
        "{e}"
    );
    // A missing field.
    let mut missing = request(0, 0, "open the drawer");
    if let rmpv::Value::Map(items) = &mut missing {
        items.retain(|(k, _)| k.as_str() != Some("observation/state"));
    }
    let e = text(bad.send_raw(gr1_policy::wire::to_bytes(&missing)).unwrap());
    assert!(e.contains("`observation/state`: missing"), "{e}");
    // The same session still works after the errors.
    assert!(bad.infer(&request(0, 0, "open the drawer")).is_ok());
    // A huge frame closes that connection only.
    let reply = bad.send_raw(vec![0u8; 2 << 20]);
    if let Ok(m) = reply {
        assert!(text(m).contains("message rejected"));
    }
    for step in 0..3 {
        assert!(good.infer(&request(step, 5, "open the drawer")).is_ok());
    }
    // /healthz
    let addr = url.trim_start_matches("ws://");
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut body = String::new();
    s.read_to_string(&mut body).unwrap();
    assert!(
        body.starts_with("HTTP/1.1 200 OK") && body.ends_with("OK"),
        "{body}"
    );
}

#[test]
fn bounded_load_test_reports_latencies_without_failures() {
    let (url, _server) = start(ServerConfig::default());
    let report = gr1_policy::bench::load_test(&url, 3, 4, |client, step| {
        request(step, client, "open the drawer")
    })
    .unwrap();
    assert_eq!(report.failed, 0);
    assert_eq!(report.latencies_ms.len(), 12);
    eprintln!("{report}");
    assert!(report.p99_ms() >= report.p50_ms());
}

/// The Python client (openpi's msgpack-numpy encoding) gets the same actions. Skipped with a
/// message where Python lacks msgpack/numpy/websockets, unless GR1_REQUIRE_PYTHON=1 (CI).
#[test]
fn the_python_openpi_style_client_gets_the_library_actions() {
    let Some(python) = gr1_testkit::python_with(&["msgpack", "numpy", "websockets"]) else {
        return;
    };
    let (url, _server) = start(ServerConfig::default());
    let script = gr1_testkit::repo_root().join("scripts/gr1_client.py");
    let out = Command::new(&python)
        .arg(script)
        .args([
            "--url",
            &url,
            "--check",
            "4",
            "--prompt",
            "open the drawer",
            "--salt",
            "0",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let model = model();
    let mut local = policy(&model, InferenceMode::Cached);
    local.reset("open the drawer").unwrap();
    let mut steps = 0;
    for line in stdout.lines().skip(1) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let step = v["step"].as_u64().unwrap() as usize;
        let want = local.step(&observation(step, 0)).unwrap().to_vec();
        for (g, w) in v["actions"].as_array().unwrap().iter().zip(want) {
            assert!(
                (g.as_f64().unwrap() as f32 - w).abs() <= 1e-5,
                "step {step}: {line}"
            );
        }
        steps += 1;
    }
    assert_eq!(steps, 4);
}

#[test]
fn a_server_with_known_instructions_answers_a_new_phrasing_as_its_nearest() {
    let model = model();
    let texts = vec![
        "open the drawer".to_string(),
        "turn on the led light".to_string(),
    ];
    let known = Arc::new(gr1_policy::KnownInstructions::new(&model, &tokenizer(), texts).unwrap());
    let (url, _server) = start(ServerConfig {
        known: Some(Arc::clone(&known)),
        ..ServerConfig::default()
    });
    let mut client = PolicyClient::connect(&url).unwrap();
    let count =
        gr1_policy::wire::get(client.metadata(), "known_instructions").and_then(|v| v.as_u64());
    assert_eq!(count, Some(2));
    let new = "please open that drawer";
    let snap = known.nearest(&model, &tokenizer(), new).unwrap();
    let mut local = policy(&model, InferenceMode::Cached);
    local.reset(&snap.text).unwrap();
    for step in 0..4 {
        let got = actions(&client.infer(&request(step, 0, new)).unwrap()).unwrap();
        let want = local.step(&observation(step, 0)).unwrap().to_vec();
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-5, "step {step}: {got:?} vs {want:?}");
        }
    }
    client.close();
}
