//! The `floorloc` binary: parse the command line, start logging, hand over
//! to the library.

use clap::{Parser, Subcommand};

use floorloc::cli::{ClientCommand, Connection};
use floorloc::config::Config;

#[derive(Parser)]
#[command(name = "floorloc", version, about = "Where a camera stands on a floor plan (SLoFT), as a gRPC service")]
struct Cli {
    #[command(subcommand)]
    command: Command,
    #[command(flatten)]
    connection: Connection,
}

#[derive(Subcommand)]
enum Command {
    /// Run the server.
    Serve(Box<Config>),
    #[command(flatten)]
    Client(ClientCommand),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // Where the CPU layout pins them (`--network-cpus auto`, the default,
    // on two CPUs or more; --inference-cpus; --network-cpus LIST) the
    // runtime's threads (workers and blocking pool) keep to the network's CPUs.
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    if let Command::Serve(config) = &cli.command {
        match config.cpu_layout() {
            Ok(Some(layout)) => {
                let network = layout.network;
                builder
                    .worker_threads(network.len())
                    .on_thread_start(move || floorloc::affinity::pin_or_warn(&network, "runtime thread"));
            }
            Ok(None) => {}
            Err(e) => {
                eprintln!("floorloc: {e}");
                return std::process::ExitCode::FAILURE;
            }
        }
    }
    let runtime = match builder.enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("floorloc: cannot start the async runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let result = match cli.command {
        Command::Serve(config) => {
            floorloc::telemetry::init(config.log_format);
            runtime.block_on(floorloc::run(*config)).map_err(|e| e.to_string())
        }
        Command::Client(command) => {
            runtime.block_on(floorloc::cli::run(&cli.connection, command)).map_err(|e| format!("{e:#}"))
        }
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("floorloc: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
