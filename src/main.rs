//! msg-server command line: serve | infer | eval | embed | calibrate | detect | bench | store.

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
    /// Serve the HTTP API: sessions, frame upload, streaming, incremental graph JSON.
    /// Boxed: its many flags make it far larger than the other commands' arguments.
    Serve(Box<cli::serve::ServeArgs>),
    /// Run the published inference over an MSG dataset folder; writes results.json and
    /// embeddings.safetensors per video.
    Infer(cli::infer::InferArgs),
    /// Score predictions (results.json per video) against an MSG dataset: PP/PO/graph IoU, Recall@1.
    Eval(cli::eval::EvalArgs),
    /// Place/object vectors of one video in the fixture layout, to diff against the published code.
    Embed(cli::embed::EmbedArgs),
    /// Sweep place/object thresholds on a posed MSG dataset: best thresholds and a PNG of the curves.
    Calibrate(cli::calibrate::CalibrateArgs),
    /// GroundingDINO boxes for image files (JSON keyed by file name without extension).
    Detect(cli::detect::DetectArgs),
    /// Throughput of the published configuration (random weights of the real shapes) or of the mapper.
    Bench(cli::bench::BenchArgs),
    /// The session store: `store check` reports damaged sessions (exit status 2), exports
    /// one (`--export ID FILE`) or drops them and keeps the rest (`--drop-damaged`).
    Store(cli::store::StoreArgs),
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    msg_server::model::kernels::alloc::keep_large_blocks();
    let result = match Cli::parse().command {
        Command::Serve(a) => tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .map_err(anyhow::Error::from)
            .and_then(|rt| rt.block_on(async move { msg_server::server::run(a.into_config()?).await })),
        Command::Infer(a) => cli::infer::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Embed(a) => cli::embed::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Detect(a) => cli::detect::run(a),
        Command::Calibrate(a) => cli::calibrate::run(a),
        // Damaged sessions remain: the report is printed, the status says so.
        Command::Store(a) => cli::store::run(a).map(|damaged| {
            if damaged {
                std::process::exit(2)
            }
        }),
    };
    if let Err(e) = result {
        // One line naming the file and field: the error chain joined.
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
