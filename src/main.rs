//! msg-server command line: serve | infer | eval | embed.

use clap::{Parser, Subcommand};
use msg_server::cli;

#[derive(Parser)]
#[command(name = "msg-server", version, about = "Multiview Scene Graph (AoMSG) inference: service and tools")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the published inference over an MSG dataset folder; writes results.json and
    /// embeddings.safetensors per video.
    Infer(cli::infer::InferArgs),
    /// Score predictions (results.json per video) against an MSG dataset: PP/PO/graph IoU, Recall@1.
    Eval(cli::eval::EvalArgs),
    /// Place/object vectors of one video in the fixture layout, to diff against the published code.
    Embed(cli::embed::EmbedArgs),
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Command::Infer(a) => cli::infer::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Embed(a) => cli::embed::run(a),
    };
    if let Err(e) = result {
        // One line naming the file and field: the error chain joined.
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
