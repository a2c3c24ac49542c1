//! `gr1 predict`: run a model folder on an inputs file.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use candle_core::Device;
use gr1_model::io::{inputs_from_tensors, read_input_tensors};
use gr1_model::weights::write_safetensors;
use gr1_model::{load_model_dir, TrainingTargets};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A model folder written by `gr1 convert`.
    #[arg(long)]
    model: PathBuf,
    /// Inputs stored like the parity fixture: rgb, hand_rgb (U8 raw or F32 normalised),
    /// state_arm, state_gripper, language (token ids), attention_mask.
    #[arg(long)]
    inputs: PathBuf,
    /// Where to write the predictions (official names).
    #[arg(long)]
    out: PathBuf,
    /// Comma-separated training targets: act_pred, fwd_pred, fwd_pred_hand.
    #[arg(long, default_value = "act_pred,fwd_pred,fwd_pred_hand", value_parser = TrainingTargets::parse)]
    training_target: TrainingTargets,
    /// Also write the intermediates (`inter.*`: CLIP, MAE, resampler, trunk input and output).
    #[arg(long)]
    trace: bool,
    /// Instruction of each batch row, tokenised with CLIP's tokenizer; replaces the `language`
    /// tensor of the inputs file. Repeat once per row.
    #[arg(long = "instruction")]
    instructions: Vec<String>,
    /// Cut instructions longer than 77 tokens instead of failing.
    #[arg(long)]
    truncate: bool,
    /// Run on inputs with NaN or infinite values and write non-finite outputs, with a warning
    /// (by default either is an error).
    #[arg(long)]
    allow_nan: bool,
    #[command(flatten)]
    speed: super::SpeedArgs,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let dev = args.speed.device()?;
    let (model, _) = load_model_dir(&args.model, &dev, args.speed.kernels()?)?;
    let cfg = model.config().clone();
    let mut tensors = read_input_tensors(&args.inputs, &dev)?;
    if !args.instructions.is_empty() {
        let tok = gr1_model::sources::load_tokenizer(&super::hub_options());
        let mut ids = Vec::new();
        for text in &args.instructions {
            ids.extend(tok.encode(text, args.truncate)?);
        }
        let n = args.instructions.len();
        tensors.insert(
            "language".into(),
            candle_core::Tensor::from_vec(ids, (n, 77), &dev)?,
        );
    }
    let inputs = inputs_from_tensors(&args.inputs.display().to_string(), tensors, &cfg)?;
    let mut named = vec![
        ("rgb", &inputs.rgb),
        ("attention_mask", &inputs.attention_mask),
    ];
    named.extend(inputs.hand_rgb.as_ref().map(|t| ("hand_rgb", t)));
    if let Some(s) = &inputs.state {
        named.extend([("state_arm", &s.arm), ("state_gripper", &s.gripper)]);
    }
    let nan_check = |what: &str, named: &[(&str, &candle_core::Tensor)]| -> Result<()> {
        for (name, t) in named {
            if let Some((n, i, v)) = gr1_model::io::non_finite(t)? {
                let msg = format!("{what} `{name}` has {n} non-finite values (the first, at flat index {i}, is {v})");
                if !args.allow_nan {
                    anyhow::bail!("{msg}; pass --allow-nan to run anyway");
                }
                eprintln!("warning: {msg}");
            }
        }
        Ok(())
    };
    nan_check(&format!("{}:", args.inputs.display()), &named)?;
    let layout = cfg.layout(args.training_target);
    let mut trace = BTreeMap::new();
    let out = model.forward(&inputs, &layout, None, args.trace.then_some(&mut trace))?;
    nan_check("the output", &out.named())?;
    let mut tensors: BTreeMap<String, candle_core::Tensor> = out
        .named()
        .into_iter()
        .map(|(n, t)| Ok((n.to_string(), t.to_device(&Device::Cpu)?)))
        .collect::<Result<_>>()?;
    for (n, t) in trace {
        tensors.insert(n, t.to_device(&Device::Cpu)?);
    }
    write_safetensors(&args.out, &tensors, None)?;
    for (name, t) in &tensors {
        println!("{name}: {:?}", t.dims());
    }
    println!("wrote {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}
