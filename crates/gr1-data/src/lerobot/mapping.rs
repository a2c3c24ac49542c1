//! Which features of a LeRobot dataset feed which GR-1 input: the cameras, the arm and gripper
//! dimensions of the state and the action, the gripper's ±1 rule, and the normalisation.
//! [`Mapping::propose`] reads it off `info.json`'s names and shapes; [`Mapping::apply`] takes
//! `KEY=ROLE` overrides, and the whole mapping is JSON.

use serde::{Deserialize, Serialize};

use super::meta::{FeatureStats, Info};

/// How the action's arm values become the model's targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionMode {
    /// The values as the dataset stores them (relative or absolute, as it recorded them).
    AsStored,
    /// Action minus state, dimension by dimension (absolute targets made relative; the state's
    /// and the action's arm dimensions must pair up).
    MinusState,
}

/// Which side of the threshold is open.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OpenWhen {
    /// Values above the threshold mean open (a gripper width, most datasets).
    Above,
    /// Values below the threshold mean open.
    Below,
}

/// The gripper rule: a continuous gripper value `v` becomes +1 (open) when it lies on the
/// `open_when` side of its threshold, else -1 (closed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gripper {
    /// Threshold of the state's gripper value (default: midway between its min and max in
    /// `meta/stats.json`).
    pub state_threshold: f64,
    /// Threshold of the action's gripper value (default: midway between its min and max).
    pub action_threshold: f64,
    /// Which side is open.
    pub open_when: OpenWhen,
    /// Also regress the action's gripper value as one more arm value (the gripper head still
    /// learns the ±1 rule); `gr1 serve` then answers with the regressed value.
    pub as_arm: bool,
}

impl Gripper {
    /// `v` as ±1 against `threshold`.
    pub fn sign(&self, v: f64, threshold: f64) -> f32 {
        let open = match self.open_when {
            OpenWhen::Above => v > threshold,
            OpenWhen::Below => v < threshold,
        };
        if open {
            1.0
        } else {
            -1.0
        }
    }
}

/// The mapping from a dataset's features to GR-1's inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mapping {
    /// The static (third-person) camera key.
    pub static_camera: String,
    /// The wrist camera key, if the model reads one.
    pub wrist_camera: Option<String>,
    /// The state feature key.
    pub state: String,
    /// Its arm dimensions.
    pub state_arm: Vec<usize>,
    /// Its gripper dimension (None: the gripper state is always "closed").
    pub state_gripper: Option<usize>,
    /// The action feature key.
    pub action: String,
    /// Its arm dimensions.
    pub action_arm: Vec<usize>,
    /// Its gripper dimension (None: the gripper target is always "close").
    pub action_gripper: Option<usize>,
    /// The gripper rule.
    pub gripper: Gripper,
    /// How arm actions become targets.
    pub actions: ActionMode,
    /// Standardise the arm state and action with the dataset's mean and std (`meta/stats.json`).
    pub normalize: bool,
}

/// What a proposal chose and why, one line each.
pub type Reasons = Vec<String>;

fn contains_any(key: &str, words: &[&str]) -> bool {
    let k = key.to_ascii_lowercase();
    words.iter().any(|w| k.contains(w))
}

const WRIST: &[&str] = &["wrist", "hand", "gripper", "eye_in_hand", "ego"];
const STATIC: &[&str] = &[
    "top",
    "front",
    "static",
    "agentview",
    "high",
    "main",
    "scene",
    "exterior",
    "base",
    "image",
];

fn is_gripper_name(n: &str) -> bool {
    contains_any(n, &["gripper", "grip", "finger", "claw"])
}

fn midway(stats: Option<&FeatureStats>, dim: Option<usize>) -> f64 {
    match (stats, dim) {
        (Some(s), Some(d)) => match (s.min.get(d), s.max.get(d)) {
            (Some(lo), Some(hi)) => (lo + hi) / 2.0,
            _ => 0.0,
        },
        _ => 0.0,
    }
}

impl Mapping {
    /// A mapping read off `info`'s feature names and shapes (and `stats` for the gripper
    /// thresholds), with the reason for each choice.
    pub fn propose(
        info: &Info,
        stats: &std::collections::BTreeMap<String, FeatureStats>,
    ) -> std::result::Result<(Self, Reasons), String> {
        let mut why = Vec::new();
        let cams = info.cameras();
        if cams.is_empty() {
            return Err("the dataset has no camera (no `video` or `image` feature)".into());
        }
        let wrist = cams
            .iter()
            .find(|k| contains_any(k, WRIST))
            .map(|k| k.to_string());
        let static_camera = cams
            .iter()
            .filter(|k| Some(k.to_string()) != wrist)
            .find(|k| contains_any(k, STATIC))
            .or_else(|| cams.iter().find(|k| Some(k.to_string()) != wrist))
            .unwrap_or(&cams[0])
            .to_string();
        why.push(format!(
            "static camera: {static_camera} (the first camera not named as a wrist view)"
        ));
        let wrist = wrist.filter(|w| *w != static_camera);
        match &wrist {
            Some(w) => why.push(format!("wrist camera: {w} (named wrist/hand/gripper)")),
            None => why.push("wrist camera: none (no camera is named wrist/hand/gripper)".into()),
        }
        let vector = |k: &str| {
            info.features
                .get(k)
                .is_some_and(|f| !f.is_camera() && f.shape.len() == 1)
        };
        let state = if vector("observation.state") {
            "observation.state".to_string()
        } else {
            info.features
                .keys()
                .find(|k| k.starts_with("observation.") && vector(k))
                .cloned()
                .ok_or(
                    "no state feature (a 1-D `observation.*` vector such as observation.state)",
                )?
        };
        let action = if vector("action") {
            "action".to_string()
        } else {
            info.features
                .keys()
                .find(|k| k.starts_with("action") && vector(k))
                .cloned()
                .ok_or("no action feature (a 1-D `action` vector)")?
        };
        let split = |key: &str, why: &mut Reasons| -> (Vec<usize>, Option<usize>) {
            let f = &info.features[key];
            let n = f.width();
            let grippers: Vec<usize> = (0..n)
                .filter(|&i| f.names.get(i).is_some_and(|n| is_gripper_name(n)))
                .collect();
            let g = grippers.first().copied();
            let arm: Vec<usize> = (0..n).filter(|i| !grippers.contains(i)).collect();
            match g {
                Some(g) => why.push(format!(
                    "{key}: arm = dims {arm:?}, gripper = dim {g} (`{}`){}",
                    f.names[g],
                    if grippers.len() > 1 {
                        format!(
                            "; dims {:?} also name the gripper and are unused (map them with \
                             `{key}[i]=arm`)",
                            &grippers[1..]
                        )
                    } else {
                        String::new()
                    }
                )),
                None => why.push(format!(
                    "{key}: arm = all {n} dims, no gripper (no dimension is named gripper; \
                     map one with `{key}[i]=gripper`)"
                )),
            }
            (arm, g)
        };
        let (state_arm, state_gripper) = split(&state, &mut why);
        let (action_arm, action_gripper) = split(&action, &mut why);
        let gripper = Gripper {
            state_threshold: midway(stats.get(&state), state_gripper),
            action_threshold: midway(stats.get(&action), action_gripper),
            open_when: OpenWhen::Above,
            as_arm: false,
        };
        if state_gripper.is_some() || action_gripper.is_some() {
            why.push(format!(
                "gripper: open (+1) above {:.4} (state) and {:.4} (action), midway between the \
                 min and max of meta/stats.json; `gripper.open=below` flips it",
                gripper.state_threshold, gripper.action_threshold
            ));
        }
        let normalize = stats.contains_key(&state) && stats.contains_key(&action);
        why.push(if normalize {
            "normalize: arm state and action standardised with meta/stats.json's mean and std"
                .into()
        } else {
            "normalize: off (meta/stats.json lacks the state or the action)".into()
        });
        why.push("actions: as stored".into());
        Ok((
            Self {
                static_camera,
                wrist_camera: wrist,
                state,
                state_arm,
                state_gripper,
                action,
                action_arm,
                action_gripper,
                gripper,
                actions: ActionMode::AsStored,
                normalize,
            },
            why,
        ))
    }

    /// Applies one `KEY=ROLE` override:
    /// * `CAMERA=static`, `CAMERA=wrist`, `CAMERA=none` (drops the wrist camera);
    /// * `KEY=state`, `KEY=action` (which vector feature);
    /// * `KEY[i]=gripper`, `KEY[i:j]=arm` or `KEY[i,j,k]=arm` on the state or action feature;
    /// * `gripper=arm` (also regress the gripper action), `gripper.open=above|below`,
    ///   `gripper.state_threshold=X`, `gripper.action_threshold=X`;
    /// * `actions=as_stored|minus_state`, `normalize=true|false`.
    pub fn apply(&mut self, info: &Info, spec: &str) -> std::result::Result<(), String> {
        let (key, role) = spec
            .split_once('=')
            .ok_or_else(|| format!("`{spec}`: expected KEY=ROLE"))?;
        let (key, role) = (key.trim(), role.trim());
        let number = |r: &str| -> std::result::Result<f64, String> {
            r.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| format!("`{spec}`: expected a number"))
        };
        match key {
            "gripper" => match role {
                "arm" => self.gripper.as_arm = true,
                "binary" => self.gripper.as_arm = false,
                _ => return Err(format!("`{spec}`: gripper=arm or gripper=binary")),
            },
            "gripper.open" => {
                self.gripper.open_when = match role {
                    "above" => OpenWhen::Above,
                    "below" => OpenWhen::Below,
                    _ => return Err(format!("`{spec}`: gripper.open=above or below")),
                }
            }
            "gripper.state_threshold" => self.gripper.state_threshold = number(role)?,
            "gripper.action_threshold" => self.gripper.action_threshold = number(role)?,
            "actions" => {
                self.actions = match role {
                    "as_stored" => ActionMode::AsStored,
                    "minus_state" => ActionMode::MinusState,
                    _ => return Err(format!("`{spec}`: actions=as_stored or minus_state")),
                }
            }
            "normalize" => {
                self.normalize = role
                    .parse()
                    .map_err(|_| format!("`{spec}`: normalize=true or false"))?
            }
            _ => {
                let (feature, dims) = match key.split_once('[') {
                    Some((f, rest)) => {
                        let inner = rest.strip_suffix(']').ok_or_else(|| {
                            format!("`{spec}`: expected KEY[i], KEY[i:j] or KEY[i,j]")
                        })?;
                        (
                            f,
                            Some(parse_dims(inner).map_err(|m| format!("`{spec}`: {m}"))?),
                        )
                    }
                    None => (key, None),
                };
                let f = info.features.get(feature).ok_or_else(|| {
                    format!(
                        "`{spec}`: the dataset has no feature `{feature}` (it has: {})",
                        info.features.keys().cloned().collect::<Vec<_>>().join(", ")
                    )
                })?;
                match (dims, role) {
                    (None, "static") | (None, "wrist") | (None, "none") if !f.is_camera() => {
                        return Err(format!("`{spec}`: {feature} is not a camera"))
                    }
                    (None, "static") => self.static_camera = feature.into(),
                    (None, "wrist") => self.wrist_camera = Some(feature.into()),
                    (None, "none") => {
                        if self.wrist_camera.as_deref() == Some(feature) {
                            self.wrist_camera = None
                        } else {
                            return Err(format!("`{spec}`: only the wrist camera can be dropped"));
                        }
                    }
                    (None, "state") | (None, "action") if f.is_camera() || f.shape.len() != 1 => {
                        return Err(format!("`{spec}`: {feature} is not a 1-D vector"))
                    }
                    (None, "state") => {
                        self.state = feature.into();
                        self.state_arm = (0..f.width()).collect();
                        self.state_gripper = None;
                    }
                    (None, "action") => {
                        self.action = feature.into();
                        self.action_arm = (0..f.width()).collect();
                        self.action_gripper = None;
                    }
                    (Some(d), role) => {
                        if let Some(&bad) = d.iter().find(|&&i| i >= f.width()) {
                            return Err(format!(
                                "`{spec}`: {feature} has {} dims, no dim {bad}",
                                f.width()
                            ));
                        }
                        let is_state = feature == self.state;
                        if !is_state && feature != self.action {
                            return Err(format!(
                                "`{spec}`: {feature} is neither the state ({}) nor the action ({})",
                                self.state, self.action
                            ));
                        }
                        let (arm, grip) = if is_state {
                            (&mut self.state_arm, &mut self.state_gripper)
                        } else {
                            (&mut self.action_arm, &mut self.action_gripper)
                        };
                        match role {
                            "arm" => {
                                *arm = d.clone();
                                if grip.is_some_and(|g| d.contains(&g)) {
                                    *grip = None;
                                }
                            }
                            "gripper" if d.len() == 1 => {
                                *grip = Some(d[0]);
                                arm.retain(|&i| i != d[0]);
                            }
                            "gripper" => return Err(format!("`{spec}`: the gripper is one dim")),
                            "none" => {
                                arm.retain(|i| !d.contains(i));
                                if grip.is_some_and(|g| d.contains(&g)) {
                                    *grip = None;
                                }
                            }
                            _ => {
                                return Err(format!(
                                    "`{spec}`: a dim range takes arm, gripper or none"
                                ))
                            }
                        }
                    }
                    (None, r) => {
                        return Err(format!(
                            "`{spec}`: unknown role `{r}` (static, wrist, none, state, action)"
                        ))
                    }
                }
            }
        }
        self.check(info)
    }

    /// Checks the mapping against `info`: keys exist, dims are in range, the arm is not empty.
    pub fn check(&self, info: &Info) -> std::result::Result<(), String> {
        for (what, key) in [
            ("static_camera", Some(&self.static_camera)),
            ("wrist_camera", self.wrist_camera.as_ref()),
        ] {
            if let Some(k) = key {
                if !info.features.get(k).is_some_and(|f| f.is_camera()) {
                    return Err(format!("{what}: `{k}` is not a camera of the dataset"));
                }
            }
        }
        for (what, key, arm, grip) in [
            ("state", &self.state, &self.state_arm, self.state_gripper),
            (
                "action",
                &self.action,
                &self.action_arm,
                self.action_gripper,
            ),
        ] {
            let f = info
                .features
                .get(key)
                .ok_or_else(|| format!("{what}: the dataset has no feature `{key}`"))?;
            let n = f.width();
            if arm.is_empty() {
                return Err(format!("{what}: no arm dimension"));
            }
            if let Some(&bad) = arm.iter().chain(grip.as_ref()).find(|&&i| i >= n) {
                return Err(format!("{what}: `{key}` has {n} dims, no dim {bad}"));
            }
        }
        if self.actions == ActionMode::MinusState && self.state_arm.len() != self.action_arm.len() {
            return Err(format!(
                "actions=minus_state pairs the arm dims, but the state has {} and the action {}",
                self.state_arm.len(),
                self.action_arm.len()
            ));
        }
        Ok(())
    }

    /// `state.arm_dim` of the model this mapping trains.
    pub fn state_arm_dim(&self) -> usize {
        self.state_arm.len()
    }

    /// `action_head.arm_dim` of the model this mapping trains.
    pub fn action_arm_dim(&self) -> usize {
        self.action_arm.len() + usize::from(self.gripper.as_arm && self.action_gripper.is_some())
    }

    /// The action dims the arm head regresses: the arm dims, then the gripper if `as_arm`.
    pub fn regressed_action_dims(&self) -> Vec<usize> {
        let mut d = self.action_arm.clone();
        if self.gripper.as_arm {
            d.extend(self.action_gripper);
        }
        d
    }
}

fn parse_dims(s: &str) -> std::result::Result<Vec<usize>, String> {
    let int = |x: &str| {
        x.trim()
            .parse::<usize>()
            .map_err(|_| format!("`{x}` is not an index"))
    };
    if let Some((a, b)) = s.split_once(':') {
        let (a, b) = (int(a)?, int(b)?);
        if b <= a {
            return Err(format!("the range {a}:{b} is empty"));
        }
        return Ok((a..b).collect());
    }
    s.split(',').map(int).collect()
}
