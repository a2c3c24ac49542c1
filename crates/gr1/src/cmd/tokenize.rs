//! `gr1 tokenize`: the 77 CLIP ids of an instruction, as `clip.tokenize` gives them.

use std::process::ExitCode;

use anyhow::Result;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The instruction.
    text: String,
    /// Cut instructions longer than 77 tokens (the last id becomes <|endoftext|>) instead of failing.
    #[arg(long)]
    truncate: bool,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let tok = gr1_model::sources::load_tokenizer(&super::hub_options());
    let ids = tok.encode(&args.text, args.truncate)?;
    println!("{}", serde_json::to_string(&ids)?);
    Ok(ExitCode::SUCCESS)
}
