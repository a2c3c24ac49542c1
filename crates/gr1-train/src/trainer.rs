//! The training loop's state and one optimiser step, shaped for data parallelism: a step is
//! forward + backward over micro-batches ([`Trainer::accumulate`]), then the gradients are
//! combined ([`Trainer::apply`]); an all-reduce of the accumulated gradients across GPUs slots
//! in between the two (docs/ARCHITECTURE.md, "Multi-GPU").

use std::collections::{BTreeMap, BTreeSet};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use gr1_data::Batch;
use gr1_encoders::ClipTokenizer;
use gr1_model::weights::{is_trainable, LoadedWeights, WeightStore};
use gr1_model::{Gr1, Gr1Config, Gr1Inputs, RobotState, TrainingTargets};
use gr1_transformer::{DropoutStream, KernelSet, Kernels, TokenLayout};

use crate::config::{Stage, TextEncoderInit, TrainConfig};
use crate::dist::{Collective, Single};
use crate::error::{Result, TrainError};
use crate::feature_cache::FeatureCache;
use crate::losses::{gr1_loss, gr1_loss_shared, LossParts, LossShares};
use crate::optim::{Accumulated, AdamW};
use crate::schedule::lr_at;
use crate::standardise::InputStats;

/// Where the run is.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    /// Optimiser steps taken.
    pub step: u64,
    /// Current epoch.
    pub epoch: u64,
    /// Optimiser steps taken within the current epoch.
    pub step_in_epoch: u64,
    /// Optimiser steps per epoch.
    pub steps_per_epoch: u64,
    /// Samples consumed.
    pub samples: u64,
}

/// What one optimiser step did.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct StepReport {
    /// The step number (after the update).
    pub step: u64,
    /// Learning rate used.
    pub lr: f64,
    /// Loss parts averaged over the micro-batches.
    pub loss: LossParts,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Samples in the step.
    pub samples: usize,
}

/// The `Var`s of `varmap` by name.
pub(crate) fn vars_by_name(varmap: &VarMap) -> BTreeMap<String, Var> {
    varmap
        .data()
        .lock()
        .expect("varmap")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// `slot` (the fresh tensor `name`) replaced by `src` from `source`, in f32: refused when the
/// shapes differ.
fn load_into(slot: &mut Tensor, name: &str, src: &Tensor, source: &str) -> Result<()> {
    if src.dims() != slot.dims() {
        return Err(TrainError::Checkpoint(format!(
            "`{name}` has shape {:?} in {source}, the configuration wants {:?}: the config does not fit {source}",
            src.dims(),
            slot.dims()
        )));
    }
    // A trainer is built on the CPU (and then moved): so are the tensors it starts from.
    *slot = src.to_dtype(DType::F32)?.to_device(&Device::Cpu)?;
    Ok(())
}

fn trainable_with_image_encoder(name: &str) -> bool {
    is_trainable(name) || name.starts_with("model_mae.")
}

fn trainable_with_text_encoder(name: &str) -> bool {
    is_trainable(name) || name.starts_with("model_clip.")
}

fn trainable_with_both_encoders(name: &str) -> bool {
    trainable_with_image_encoder(name) || name.starts_with("model_clip.")
}

/// Keys that start fresh when fine-tuning from a pre-trained checkpoint (paper 3.3: the state
/// encoder, the \[ACT\] query and the action head are new).
pub fn fresh_for_finetuning(name: &str) -> bool {
    [
        "embed_arm_state.",
        "embed_gripper_state.",
        "embed_state.",
        "action_queries.",
        "pred_act_mlps.",
        "pred_arm_act.",
        "pred_gripper_act.",
    ]
    .iter()
    .any(|p| name.starts_with(p))
}

/// A model being trained.
pub struct Trainer {
    /// The model (its trainable tensors are the optimiser's `Var`s).
    pub model: Gr1,
    /// The optimiser.
    pub opt: AdamW,
    /// The run's hyper-parameters.
    pub cfg: TrainConfig,
    /// Position in the run.
    pub state: TrainState,
    frozen: BTreeMap<String, Tensor>,
    tokenizer: ClipTokenizer,
    /// Trainable tensors that were initialised fresh in this run (not loaded).
    fresh: BTreeSet<String>,
    /// Frozen-encoder outputs read instead of computed ([`Trainer::use_feature_cache`]).
    cache: Option<std::sync::Arc<FeatureCache>>,
    /// More files of the model folder, written into every checkpoint beside the weights (name
    /// -> contents), such as `lerobot.json`: what `gr1 serve` needs to answer in a dataset's
    /// units.
    pub model_files: BTreeMap<String, String>,
}

impl Trainer {
    /// Trains from `cache` instead of running the frozen encoders: refused when an encoder is
    /// trained, when augmentation is on, or when the cache was built with other encoder
    /// weights or another image size.
    pub fn use_feature_cache(&mut self, cache: std::sync::Arc<FeatureCache>) -> Result<()> {
        let fingerprint = crate::feature_cache::encoder_fingerprint(&self.frozen_tensors())?;
        let size = self.model.config().mae.img_size;
        if let Some(why) = cache.unusable(&self.cfg, size, &fingerprint) {
            return Err(cache.refused(&why));
        }
        self.cache = Some(cache);
        Ok(())
    }

    /// The encoder outputs of `batch`: from the feature cache when one is in use.
    pub(crate) fn encoded(
        &self,
        batch: &Batch,
        inputs: &Gr1Inputs,
    ) -> Result<gr1_model::EncodedInputs> {
        let layout = self.layout();
        match &self.cache {
            None => Ok(self.model.encode_inputs(inputs, &layout, None)?),
            Some(c) => {
                // The cache reads its shards into host memory; the features follow the model.
                let e = c.encoded(batch, inputs, &self.model, layout.hand)?;
                let dev = inputs.rgb.device();
                let mae = |f: gr1_encoders::MaeFeatures| -> Result<_> {
                    Ok(gr1_encoders::MaeFeatures {
                        cls: f.cls.to_device(dev)?,
                        patches: f.patches.to_device(dev)?,
                    })
                };
                Ok(gr1_model::EncodedInputs {
                    language: e.language.to_device(dev)?,
                    rgb: mae(e.rgb)?,
                    hand: e.hand.map(mae).transpose()?,
                })
            }
        }
    }

    /// Folds the inputs' statistics over `samples` into `embed_arm_state` and `embed_lang`,
    /// where those layers start fresh in this run, then scales `embed_state` and `embed_lang`
    /// so that the state and language tokens vary across the data by about 1 per dimension
    /// (the timestep embedding's scale); returns what was measured and done
    /// ([`crate::standardise`]).
    pub fn standardise_inputs(&mut self, samples: &[gr1_data::Sample]) -> Result<InputStats> {
        crate::standardise::standardise(self, samples)
    }

    fn build(
        model_cfg: &Gr1Config,
        store: &WeightStore,
        cfg: TrainConfig,
        tokenizer: ClipTokenizer,
        device: &Device,
    ) -> Result<Self> {
        let varmap = VarMap::new();
        let pick: fn(&str) -> bool = match (cfg.train_image_encoder, cfg.train_text_encoder) {
            (true, true) => trainable_with_both_encoders,
            (true, false) => trainable_with_image_encoder,
            (false, true) => trainable_with_text_encoder,
            (false, false) => is_trainable,
        };
        let (vb, recorder) = store.builder_with(DType::F32, device, Some(&varmap), Some(pick));
        let model = Gr1::new(model_cfg, cfg.kernels, vb)?;
        let loaded = LoadedWeights::check(store, &recorder)?;
        let vars = vars_by_name(&varmap);
        let frozen = loaded
            .tensors
            .into_iter()
            .filter(|(k, _)| !vars.contains_key(k))
            .collect();
        let fresh = vars.keys().cloned().collect();
        let opt = AdamW::new(vars, cfg.betas, cfg.eps, cfg.weight_decay)?;
        Ok(Self {
            model,
            opt,
            cfg,
            state: TrainState::default(),
            frozen,
            tokenizer,
            fresh,
            cache: None,
            model_files: BTreeMap::new(),
        })
    }

    /// A model initialised from scratch (seeded by `cfg.seed`).
    pub fn fresh(
        model_cfg: &Gr1Config,
        cfg: TrainConfig,
        tokenizer: ClipTokenizer,
    ) -> Result<Self> {
        Self::fresh_with(model_cfg, cfg, tokenizer, &BTreeMap::new())
    }

    /// [`Self::fresh`], except that the tensors in `pretrained` (e.g. an image encoder
    /// pre-trained on its own, `model_mae.*`) replace their fresh initialisation. Every
    /// trainable tensor still counts as fresh to [`Self::standardise_inputs`]. A name the
    /// model lacks, or a shape it does not have, is an error.
    pub fn fresh_with(
        model_cfg: &Gr1Config,
        cfg: TrainConfig,
        tokenizer: ClipTokenizer,
        pretrained: &BTreeMap<String, Tensor>,
    ) -> Result<Self> {
        let seeded = WeightStore::seeded(cfg.seed);
        if pretrained.is_empty() && cfg.text_encoder_init == TextEncoderInit::Random {
            return Self::build(model_cfg, &seeded, cfg, tokenizer, &Device::Cpu);
        }
        let (_, init) = gr1_model::build_model(model_cfg, &seeded, &Device::Cpu, cfg.kernels)?;
        let mut all = init.tensors;
        if cfg.text_encoder_init == TextEncoderInit::BagOfWords {
            gr1_encoders::bag_of_words_init(&mut all, "model_clip.", &model_cfg.clip)?;
        }
        for (name, t) in pretrained {
            let Some(slot) = all.get_mut(name) else {
                return Err(TrainError::Checkpoint(format!(
                    "pre-trained tensor `{name}` is not a tensor of this model"
                )));
            };
            load_into(slot, name, t, "the pre-trained tensors")?;
        }
        let store = WeightStore::from_tensors("initial weights", all.into_iter().collect());
        Self::build(model_cfg, &store, cfg, tokenizer, &Device::Cpu)
    }

    /// A model initialised from `tensors` (a converted official model, a pre-trained checkpoint):
    /// every tensor whose name satisfies `reinit` (and any the file lacks) starts fresh instead.
    pub fn from_tensors(
        model_cfg: &Gr1Config,
        tensors: BTreeMap<String, Tensor>,
        reinit: fn(&str) -> bool,
        cfg: TrainConfig,
        tokenizer: ClipTokenizer,
    ) -> Result<(Self, Vec<String>)> {
        let seeded = WeightStore::seeded(cfg.seed);
        let (_, init) = gr1_model::build_model(model_cfg, &seeded, &Device::Cpu, cfg.kernels)?;
        let mut all = init.tensors;
        let mut fresh = Vec::new();
        for (name, t) in all.iter_mut() {
            match tensors.get(name) {
                Some(src) if !reinit(name) => load_into(t, name, src, "the checkpoint")?,
                _ => fresh.push(name.clone()),
            }
        }
        let store = WeightStore::from_tensors("initial weights", all.into_iter().collect());
        let mut trainer = Self::build(model_cfg, &store, cfg, tokenizer, &Device::Cpu)?;
        trainer.fresh = fresh.iter().cloned().collect();
        Ok((trainer, fresh))
    }

    /// The device the trainer's parameters live on (where it was built: the CPU, until
    /// [`Self::to_device`]).
    pub fn device(&self) -> Device {
        self.opt
            .vars
            .values()
            .next()
            .map_or(Device::Cpu, |v| v.device().clone())
    }

    /// The trainer with its model, frozen encoders and optimizer moments on `device`: a run
    /// is built (or resumed) on the CPU and then moved, and batches follow it there. The run
    /// position and the feature cache stay as they are.
    pub fn to_device(self, device: &Device) -> Result<Self> {
        if self.device().same_device(device) {
            return Ok(self);
        }
        self.rebuilt_on(device)
    }

    /// The trainer with its layers on `kernels` (bf16 products, say: see
    /// [`Kernels::for_training`](gr1_kernels::Kernels::for_training)) and on `device`. The
    /// layers hold their kernels, so a change rebuilds the model from its tensors; the run
    /// position, the moments and the feature cache stay as they are.
    pub fn with_kernels_on(mut self, kernels: Kernels, device: &Device) -> Result<Self> {
        if self.cfg.kernels == kernels {
            return self.to_device(device);
        }
        self.cfg.kernels = kernels;
        self.rebuilt_on(device)
    }

    /// [`Self::to_device`] even where the trainer is on `device` already: the model rebuilt
    /// from its tensors, the moments restored (what the tests check on the CPU).
    #[doc(hidden)]
    pub fn rebuilt_on(self, device: &Device) -> Result<Self> {
        let Trainer {
            model,
            opt,
            cfg,
            state,
            frozen,
            tokenizer,
            fresh,
            cache,
            model_files,
        } = self;
        let mut all: std::collections::HashMap<String, Tensor> = frozen.into_iter().collect();
        for (k, v) in &opt.vars {
            all.insert(k.clone(), v.as_tensor().clone());
        }
        let store = WeightStore::from_tensors("the trainer's weights", all);
        let mut moved = Self::build(model.config(), &store, cfg, tokenizer, device)?;
        let moments = opt
            .state()?
            .into_iter()
            .map(|(k, v)| Ok((k, v.to_device(device)?)))
            .collect::<Result<BTreeMap<_, _>>>()?;
        moved.opt.load_state(&moments, opt.t)?;
        moved.state = state;
        moved.fresh = fresh;
        moved.cache = cache;
        moved.model_files = model_files;
        Ok(moved)
    }

    /// `batch` on the trainer's device (a cheap clone where it is there already).
    fn on_device(&self, batch: &Batch) -> Result<Batch> {
        let dev = self.device();
        if batch.rgb.device().same_device(&dev) {
            Ok(batch.clone())
        } else {
            Ok(batch.to_device(&dev)?)
        }
    }

    /// The token layout the stage trains.
    pub fn layout(&self) -> TokenLayout {
        let mc = self.model.config();
        match self.cfg.stage {
            Stage::Pretrain => mc.pretrain_layout(),
            Stage::Finetune => mc.layout(TrainingTargets {
                act_pred: true,
                fwd_pred: self.cfg.video_prediction,
                fwd_pred_hand: self.cfg.video_prediction && mc.use_hand_rgb,
            }),
        }
    }

    /// The frozen (not trained) tensors, by checkpoint name.
    pub fn frozen_tensors(&self) -> BTreeMap<String, Tensor> {
        self.frozen.clone()
    }

    /// Was the trainable tensor `name` initialised fresh in this run (rather than loaded)?
    pub fn starts_fresh(&self, name: &str) -> bool {
        self.fresh.contains(name)
    }

    /// `(n, 77)` CLIP token ids of `texts`.
    pub fn token_ids(&self, texts: &[String]) -> Result<Tensor> {
        let mut ids = Vec::with_capacity(texts.len() * 77);
        for text in texts {
            // Never cut silently: an instruction over 77 tokens is an error naming it.
            ids.extend(self.tokenizer.encode(text, false)?);
        }
        Ok(Tensor::from_vec(ids, (texts.len(), 77), &Device::Cpu)?)
    }

    /// The model inputs of a batch (instructions tokenised with CLIP's tokenizer).
    pub fn inputs(&self, b: &Batch) -> Result<Gr1Inputs> {
        let layout = self.layout();
        let state = match (&b.arm_state, &b.gripper_state, layout.state) {
            (Some(arm), Some(gripper), true) => Some(RobotState {
                arm: arm.clone(),
                gripper: gripper.clone(),
            }),
            (_, _, true) => {
                return Err(TrainError::Checkpoint(
                    "fine-tuning needs robot data (state and actions)".into(),
                ))
            }
            _ => None,
        };
        Ok(Gr1Inputs {
            rgb: b.rgb.clone(),
            hand_rgb: if layout.hand {
                b.hand_rgb.clone()
            } else {
                None
            },
            state,
            language: self.token_ids(&b.instructions)?.to_device(b.rgb.device())?,
            attention_mask: b.attention_mask.clone(),
        })
    }

    /// The loss of `batch` without updating anything (dropout off).
    pub fn evaluate(&self, batch: &Batch) -> Result<(LossParts, gr1_model::Gr1Outputs)> {
        let batch = &self.on_device(batch)?;
        let out = self
            .model
            .forward(&self.inputs(batch)?, &self.layout(), None, None)?;
        let (_, parts) = gr1_loss(
            &out,
            batch,
            &self.cfg.loss,
            self.model.config(),
            self.cfg.kernels,
        )?;
        Ok((parts, out))
    }

    /// Forward and backward over micro-batches, gradients summed (each loss scaled by
    /// `1 / micro.len()`, so the sum is the mean gradient).
    pub fn accumulate(&self, micro: &[(Batch, String)]) -> Result<(Accumulated, LossParts)> {
        let micro: Vec<Option<&(Batch, String)>> = micro.iter().map(Some).collect();
        let (acc, parts, _) = self.accumulate_over(&micro, &Single)?;
        Ok((acc, parts))
    }

    /// [`Self::accumulate`] as one rank of a data-parallel run. `micro` holds this rank's
    /// shard of each global micro-batch (`None` where its shard is empty). Each loss part is
    /// weighted by the shard's share of the global micro-batch's valid timesteps or video
    /// targets ([`LossShares`]), then the gradients and the losses are summed over the ranks
    /// of `comm`. So every rank gets what one rank gets from the whole
    /// global batch, and applies the same update. Also returns the global sample count.
    ///
    /// Without dropout the sum equals the one-rank step within rounding. With dropout each
    /// rank draws its own masks, as under torch's DistributedDataParallel.
    pub fn accumulate_over(
        &self,
        micro: &[Option<&(Batch, String)>],
        comm: &dyn Collective,
    ) -> Result<(Accumulated, LossParts, usize)> {
        // The step's dropout masks: one stream, seeded by the run seed and the step.
        let stream = DropoutStream::new(
            self.cfg.seed ^ (self.state.step + 1).wrapping_mul(0x2545_f491_4f6c_dd1d),
        );
        // Per micro-batch: samples, valid timesteps, valid video targets; summed over ranks.
        // A single rank holds the whole batch, so it needs the sample counts only.
        let single = comm.world_size() == 1;
        let mut local = Vec::with_capacity(micro.len() * 3);
        for m in micro {
            let counts = match m {
                Some((b, _)) if !single => LossShares::counts(b)?,
                _ => [0.0; 2],
            };
            let samples = m.map_or(0, |(b, _)| b.instructions.len());
            local.extend([samples as f32, counts[0] as f32, counts[1] as f32]);
        }
        let global = if single {
            local.clone()
        } else {
            let t = Tensor::from_vec(local.clone(), local.len(), &Device::Cpu)?;
            comm.all_reduce_sum(&[t])?[0].to_vec1::<f32>()?
        };
        let mut acc = Accumulated::default();
        let mut mean = LossParts::default();
        let k = micro.len().max(1) as f64;
        let layout = self.layout();
        for (j, m) in micro.iter().enumerate() {
            let Some((batch, origins)) = m else { continue };
            let batch = &self.on_device(batch)?;
            let at = |v: &[f32]| [v[3 * j + 1] as f64, v[3 * j + 2] as f64];
            let shares = if single {
                LossShares::WHOLE
            } else {
                LossShares::of(at(&local), at(&global))
            };
            // The fused blocks hand their parameters' gradients over directly.
            let ((grads, parts), sunk) = gr1_kernels::param_grads::collect(|| {
                let inputs = self.inputs(batch)?;
                let encoded = self.encoded(batch, &inputs)?;
                let out =
                    self.model
                        .forward_encoded(&inputs, &encoded, &layout, Some(&stream), None)?;
                let (loss, parts) = gr1_loss_shared(
                    &out,
                    batch,
                    &self.cfg.loss,
                    self.model.config(),
                    self.cfg.kernels,
                    shares,
                )?;
                if !parts.total.is_finite() {
                    return Err(TrainError::NonFinite {
                        step: self.state.step + 1,
                        loss: parts.total,
                        origins: origins.clone(),
                    });
                }
                Ok(((loss / k)?.backward()?, parts))
            })?;
            acc.add(&self.opt.vars, &grads, &sunk)?;
            for (m, p) in mean.fields_mut().into_iter().zip(parts.fields()) {
                *m += p / k;
            }
        }
        if comm.world_size() > 1 {
            acc = all_reduce_grads(acc, &self.opt.vars, comm)?;
            let t = Tensor::new(mean.fields().map(|x| x as f32).as_slice(), &Device::Cpu)?;
            let sums = comm.all_reduce_sum(&[t])?[0].to_vec1::<f32>()?;
            for (m, s) in mean.fields_mut().into_iter().zip(sums) {
                *m = s as f64;
            }
        }
        let samples = global.iter().step_by(3).sum::<f32>() as usize;
        Ok((acc, mean, samples))
    }

    /// Clips and applies accumulated gradients with the scheduled learning rate.
    pub fn apply(
        &mut self,
        acc: Accumulated,
        loss: LossParts,
        samples: usize,
    ) -> Result<StepReport> {
        let grad_norm = acc.norm()?;
        if !grad_norm.is_finite() {
            return Err(TrainError::NonFinite {
                step: self.state.step + 1,
                loss: grad_norm,
                origins: "the gradient norm".into(),
            });
        }
        // Clipping's rescale of the gradients, folded into the update.
        let grad_scale = self
            .cfg
            .clip_grad_norm
            .filter(|&max| grad_norm > max)
            .map(|max| max / (grad_norm + 1e-6));
        let total = self.total_steps();
        let warmup = (self.cfg.warmup_epochs * self.state.steps_per_epoch as f64).round() as u64;
        let lr = lr_at(self.state.step, total, warmup, self.cfg.lr, self.cfg.min_lr);
        let in_place = self.cfg.kernels.set == KernelSet::Fast;
        self.opt.step_with(acc.grads(), lr, grad_scale, in_place)?;
        self.state.step += 1;
        self.state.step_in_epoch += 1;
        self.state.samples += samples as u64;
        Ok(StepReport {
            step: self.state.step,
            lr,
            loss,
            grad_norm,
            samples,
        })
    }

    /// Total optimiser steps of the run.
    pub fn total_steps(&self) -> u64 {
        let all = self.cfg.epochs as u64 * self.state.steps_per_epoch.max(1);
        self.cfg.max_steps.map_or(all, |m| m.min(all))
    }

    /// Every tensor of the model as it stands (trainable and frozen), by checkpoint name. The
    /// trainable ones are copies: a `Var` is updated in place, so a view would change with it.
    pub fn tensors(&self) -> candle_core::Result<BTreeMap<String, Tensor>> {
        let mut all = self.frozen.clone();
        for (k, v) in &self.opt.vars {
            all.insert(k.clone(), v.as_tensor().detach().copy()?);
        }
        Ok(all)
    }

    /// Replaces the optimiser state and the run position (resuming).
    pub fn restore(
        &mut self,
        opt_state: &BTreeMap<String, Tensor>,
        state: TrainState,
    ) -> Result<()> {
        self.opt.load_state(opt_state, state.step)?;
        self.state = state;
        Ok(())
    }
}

/// Sums `acc`'s gradients over the ranks of `comm`. A gradient this rank lacks counts as
/// zeros, and a parameter keeps a gradient when any rank has one.
fn all_reduce_grads(
    acc: Accumulated,
    vars: &BTreeMap<String, Var>,
    comm: &dyn Collective,
) -> Result<Accumulated> {
    let mut grads = acc.into_grads();
    let present: Vec<f32> = vars
        .keys()
        .map(|k| if grads.contains_key(k) { 1.0 } else { 0.0 })
        .collect();
    let mut tensors = vec![Tensor::from_vec(present, vars.len(), &Device::Cpu)?];
    for (k, v) in vars {
        tensors.push(match grads.remove(k) {
            Some(g) => g,
            None => v.as_tensor().zeros_like()?,
        });
    }
    let mut sums = comm.all_reduce_sum(&tensors)?.into_iter();
    let present = sums.next().expect("the presence vector").to_vec1::<f32>()?;
    Ok(Accumulated::from_grads(
        vars.keys()
            .zip(sums)
            .zip(present)
            .filter(|(_, p)| *p > 0.0)
            .map(|((k, g), _)| (k.clone(), g))
            .collect(),
    ))
}
