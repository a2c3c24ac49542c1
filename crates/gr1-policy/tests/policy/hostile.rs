//! `gr1 serve` under hostile clients, over loopback only: messages that would blow up the
//! decoder are refused before decoding, idle sessions are closed so that their slots free up,
//! half-open sockets get no thread of their own, a plain HTTP request gets a proper response,
//! and a soak test keeps every good client answered while others attack, within a bound on
//! the server's memory.

use std::io::{Read as _, Write as _};
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::common::*;
use gr1_policy::client::{actions, observation as obs_value};
use gr1_policy::wire::{check_limits, from_bytes, WireLimits};
use gr1_policy::{PolicyClient, PolicyServer, ServerConfig};
use tungstenite::Message;

fn start(config: ServerConfig) -> (String, std::net::SocketAddr, Arc<PolicyServer>) {
    let server = PolicyServer::new(model(), tokenizer(), config);
    let addr = server.spawn("127.0.0.1:0").unwrap();
    (format!("ws://{addr}"), addr, server)
}

fn request(step: usize, salt: usize) -> rmpv::Value {
    let o = observation(step, salt);
    obs_value(
        &o.rgb_static,
        o.rgb_gripper.as_ref(),
        &robot_obs(step),
        "open the drawer",
        step == 0,
    )
}

/// Resident memory of this process (the server runs in it), bytes.
fn rss_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<u64>().ok())
        .map_or(0, |kb| kb << 10)
}

#[test]
fn messages_are_checked_against_limits_before_they_are_decoded() {
    let limits = WireLimits::default();
    // 16 MB of msgpack nils in one array: used to take 1.2 GB of RSS to decode.
    let mut nils = vec![0xdd];
    nils.extend((16_000_000u32).to_be_bytes());
    nils.extend(std::iter::repeat_n(0xc0, 16_000_000));
    let e = check_limits(&nils, &limits).unwrap_err();
    assert!(e.message.contains("more than 4096 values"), "{e}");
    // An array declaring 4 billion values in 5 bytes.
    let e = from_bytes(&[0xdd, 0xff, 0xff, 0xff, 0xff]).unwrap_err();
    assert!(e.message.contains("where 0 bytes remain"), "{e}");
    // Nesting 1000 deep.
    let mut deep = vec![0x91; 1000];
    deep.push(0xc0);
    assert!(check_limits(&deep, &limits)
        .unwrap_err()
        .message
        .contains("nested deeper than 16"));
    // A string longer than allowed, a blob longer than its bytes, a reserved marker.
    let mut long = vec![0xdb];
    long.extend((70_000u32).to_be_bytes());
    long.extend(std::iter::repeat_n(b'a', 70_000));
    assert!(check_limits(&long, &limits)
        .unwrap_err()
        .message
        .contains("string"));
    assert!(check_limits(&[0xc6, 0, 0, 1, 0, 1], &limits).is_err());
    assert!(check_limits(&[0xc1], &limits).is_err());
    // A real request passes.
    let ok = gr1_policy::wire::to_bytes(&request(0, 0));
    check_limits(&ok, &limits).unwrap();
    // Over the WebSocket: an error frame, and the session keeps serving.
    let (url, _, _server) = start(ServerConfig::default());
    let mut c = PolicyClient::connect(&url).unwrap();
    match c.send_raw(nils[..1 << 20].to_vec()).unwrap() {
        Message::Text(t) => assert!(t.contains("not msgpack") || t.contains("limits"), "{t}"),
        other => panic!("expected an error frame, got {other:?}"),
    }
    assert!(actions(&c.infer(&request(0, 0)).unwrap()).is_ok());
}

#[test]
fn idle_sessions_are_closed_and_free_their_slots() {
    let (url, _, server) = start(ServerConfig {
        max_sessions: 4,
        idle_timeout: Duration::from_millis(800),
        ..ServerConfig::default()
    });
    // Four silent clients take every slot.
    let idle: Vec<_> = (0..4)
        .map(|_| PolicyClient::connect(&url).unwrap())
        .collect();
    assert_eq!(server.open_sessions(), 4);
    assert!(matches!(
        PolicyClient::connect(&url),
        Err(gr1_policy::client::ClientError::Server(m)) if m.contains("server busy")
    ));
    // Within the idle timeout (and a margin) their slots are free again.
    let mut c = connect_within(&url, Duration::from_secs(5));
    assert!(actions(&c.infer(&request(0, 0)).unwrap()).is_ok());
    drop(idle);
}

#[test]
fn half_open_sockets_get_no_thread_and_plain_http_gets_an_answer() {
    let (url, addr, server) = start(ServerConfig {
        max_connections: 8,
        handshake_timeout: Duration::from_millis(500),
        ..ServerConfig::default()
    });
    // 50 sockets that connect and send nothing: 8 wait for their handshake (then time out),
    // the rest are answered 503 at once.
    let silent: Vec<TcpStream> = (0..50).map(|_| TcpStream::connect(addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(100));
    assert!(
        server.open_connections() <= 8,
        "{}",
        server.open_connections()
    );
    let mut busy = 0;
    for mut s in silent {
        s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut reply = String::new();
        s.read_to_string(&mut reply).ok();
        if reply.starts_with("HTTP/1.1 503") {
            busy += 1;
        } else {
            assert!(reply.starts_with("HTTP/1.1 408"), "{reply:?}");
        }
    }
    assert_eq!(busy, 42);
    // A plain HTTP request (no WebSocket upgrade): 426 with a body that says what to do.
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut reply = String::new();
    s.read_to_string(&mut reply).unwrap();
    assert!(
        reply.starts_with("HTTP/1.1 426") && reply.contains("WebSocket"),
        "{reply}"
    );
    // The health check and a real client still work.
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut reply = String::new();
    s.read_to_string(&mut reply).unwrap();
    assert!(reply.starts_with("HTTP/1.1 200"), "{reply}");
    let mut c = PolicyClient::connect(&url).unwrap();
    assert!(actions(&c.infer(&request(0, 0)).unwrap()).is_ok());
}

/// A client connected within `patience`, retrying while the server is busy.
fn connect_within(url: &str, patience: Duration) -> PolicyClient {
    let started = Instant::now();
    loop {
        match PolicyClient::connect(url) {
            Ok(c) => return c,
            Err(_) if started.elapsed() < patience => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => panic!("no session within {patience:?}: {e}"),
        }
    }
}

/// `n` steps of a good client, connecting with retries while the server is busy; each reply's
/// latency in ms.
fn good_client(url: &str, salt: usize, n: usize) -> Vec<f64> {
    let mut c = connect_within(url, Duration::from_secs(10));
    (0..n)
        .map(|step| {
            let t = Instant::now();
            let reply = c
                .infer(&request(step, salt))
                .expect("a good request is answered");
            actions(&reply).expect("an action");
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect()
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Good clients before and during an attack: every good request is answered, the server's
/// memory stays within 400 MB of what it was, and the p50/p99 latencies are printed.
#[test]
fn soak_good_clients_stay_served_under_attack() {
    let (url, addr, server) = start(ServerConfig {
        max_sessions: 16,
        max_connections: 32,
        handshake_timeout: Duration::from_millis(500),
        idle_timeout: Duration::from_secs(1),
        max_message_bytes: 4 << 20,
        ..ServerConfig::default()
    });
    let (clients, steps) = (3, 20);
    let run_good = |url: &str| -> Vec<f64> {
        std::thread::scope(|s| {
            let hs: Vec<_> = (0..clients)
                .map(|i| s.spawn(move || good_client(url, i, steps)))
                .collect();
            hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
        })
    };
    let mut quiet = run_good(&url);
    let rss_before = rss_bytes();

    let stop = Arc::new(AtomicBool::new(false));
    let mut attackers = Vec::new();
    // Idle WebSocket sessions, renewed as the server closes them.
    for _ in 0..10 {
        let (stop, url) = (stop.clone(), url.clone());
        attackers.push(std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                if let Ok(c) = PolicyClient::connect(&url) {
                    std::thread::sleep(Duration::from_millis(1500));
                    drop(c);
                } else {
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        }));
    }
    // Half-open sockets, renewed.
    {
        let stop = stop.clone();
        attackers.push(std::thread::spawn(move || {
            let mut held = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                held.extend((0..20).filter_map(|_| TcpStream::connect(addr).ok()));
                if held.len() > 200 {
                    held.drain(..100);
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        }));
    }
    // Malformed frames: nils, deep nesting, lying lengths, garbage.
    for k in 0..2 {
        let (stop, url) = (stop.clone(), url.clone());
        attackers.push(std::thread::spawn(move || {
            let frames: Vec<Vec<u8>> = vec![
                {
                    let mut v = vec![0xdd];
                    v.extend((3_000_000u32).to_be_bytes());
                    v.extend(std::iter::repeat_n(0xc0, 3_000_000));
                    v
                },
                vec![0x91; 100_000],
                vec![0xdf, 0xff, 0xff, 0xff, 0xff, 0xc0],
                (0..100_000u32).map(|i| (i * 31 + k) as u8).collect(),
            ];
            let mut i = 0;
            while !stop.load(Ordering::Relaxed) {
                match PolicyClient::connect(&url) {
                    Ok(mut c) => {
                        for _ in 0..8 {
                            if c.send_raw(frames[i % frames.len()].clone()).is_err() {
                                break;
                            }
                            i += 1;
                        }
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(50)),
                }
            }
        }));
    }
    std::thread::sleep(Duration::from_millis(300));
    let mut attacked = run_good(&url);
    let rss_peak = rss_bytes();
    stop.store(true, Ordering::Relaxed);
    for a in attackers {
        a.join().unwrap();
    }
    assert_eq!(
        attacked.len(),
        clients * steps,
        "every good request answered"
    );
    let grown = rss_peak.saturating_sub(rss_before);
    eprintln!(
        "soak: {} good requests quiet p50 {:.1} ms p99 {:.1} ms; under attack p50 {:.1} ms p99 \
         {:.1} ms; RSS {:.0} MB before the attack, {:.0} MB during it (+{:.0} MB); {} connections \
         open at the end",
        quiet.len(),
        percentile(&mut quiet, 0.5),
        percentile(&mut quiet, 0.99),
        percentile(&mut attacked, 0.5),
        percentile(&mut attacked, 0.99),
        rss_before as f64 / 1e6,
        rss_peak as f64 / 1e6,
        grown as f64 / 1e6,
        server.open_connections()
    );
    assert!(grown < 400 << 20, "RSS grew by {} MB", grown >> 20);
}
