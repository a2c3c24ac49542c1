//! Loopback load test of a running server: N clients, each M steps, at the same time.

use std::time::Instant;

use rmpv::Value;

use crate::client::{actions, PolicyClient};

/// What a load test measured.
#[derive(Debug, Clone, Default)]
pub struct LoadReport {
    /// Clients run at once.
    pub clients: usize,
    /// Steps per client.
    pub steps: usize,
    /// Round-trip time of every successful request, milliseconds.
    pub latencies_ms: Vec<f64>,
    /// Requests that failed.
    pub failed: usize,
    /// Wall time of the whole test, seconds.
    pub wall_s: f64,
}

impl LoadReport {
    fn percentile(&self, q: f64) -> f64 {
        let mut v = self.latencies_ms.clone();
        v.sort_by(|a, b| a.partial_cmp(b).expect("no NaN"));
        if v.is_empty() {
            return f64::NAN;
        }
        v[((v.len() - 1) as f64 * q).round() as usize]
    }

    /// Median round trip.
    pub fn p50_ms(&self) -> f64 {
        self.percentile(0.5)
    }

    /// 99th percentile round trip.
    pub fn p99_ms(&self) -> f64 {
        self.percentile(0.99)
    }
}

impl std::fmt::Display for LoadReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} clients x {} steps: p50 {:.1} ms, p99 {:.1} ms, {} failed, {:.1} steps/s",
            self.clients,
            self.steps,
            self.p50_ms(),
            self.p99_ms(),
            self.failed,
            self.latencies_ms.len() as f64 / self.wall_s.max(1e-9)
        )
    }
}

/// Runs `clients` clients of `steps` steps each against `url`; `request(client, step)` builds
/// each observation.
pub fn load_test(
    url: &str,
    clients: usize,
    steps: usize,
    request: impl Fn(usize, usize) -> Value + Sync,
) -> Result<LoadReport, crate::client::ClientError> {
    let start = Instant::now();
    let results: Vec<Result<(Vec<f64>, usize), crate::client::ClientError>> =
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..clients)
                .map(|c| {
                    let request = &request;
                    s.spawn(move || {
                        let mut client = PolicyClient::connect(url)?;
                        let (mut lat, mut failed) = (Vec::new(), 0);
                        for step in 0..steps {
                            let t = Instant::now();
                            match client.infer(&request(c, step)).and_then(|r| actions(&r)) {
                                Ok(_) => lat.push(t.elapsed().as_secs_f64() * 1e3),
                                Err(_) => failed += 1,
                            }
                        }
                        client.close();
                        Ok((lat, failed))
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("client thread"))
                .collect()
        });
    let mut report = LoadReport {
        clients,
        steps,
        ..Default::default()
    };
    for r in results {
        let (lat, failed) = r?;
        report.latencies_ms.extend(lat);
        report.failed += failed;
    }
    report.wall_s = start.elapsed().as_secs_f64();
    Ok(report)
}

/// A synthetic CALVIN-sized observation (200 x 200 static, 84 x 84 gripper frames).
pub fn synthetic_observation(step: usize) -> crate::policy::Observation {
    let frame = |side: usize, salt: usize| crate::policy::Image {
        height: side,
        width: side,
        pixels: (0..side * side * 3)
            .map(|i| ((i * 31 + step * 17 + salt) % 251) as u8)
            .collect(),
    };
    crate::policy::Observation {
        rgb_static: frame(200, 0),
        rgb_gripper: Some(frame(84, 1)),
        arm: (0..6)
            .map(|i| (i as f32 + step as f32 * 0.1).sin())
            .collect(),
        gripper: if step % 8 < 4 { 1.0 } else { -1.0 },
    }
}

/// Resets `policy` and fills its window (`seq_len` steps), so that later steps are timed with a
/// full history.
pub fn warm_up(policy: &mut crate::policy::Gr1Policy) -> Result<(), crate::policy::PolicyError> {
    policy.reset("open the drawer")?;
    for s in 0..policy.model().config().seq_len {
        policy.step(&synthetic_observation(s))?;
    }
    Ok(())
}

/// Wall time (ms) of one step of `policy` on synthetic observation `step`.
pub fn timed_step(
    policy: &mut crate::policy::Gr1Policy,
    step: usize,
) -> Result<f64, crate::policy::PolicyError> {
    let t = Instant::now();
    policy.step(&synthetic_observation(step))?;
    Ok(t.elapsed().as_secs_f64() * 1e3)
}
