//! The `vitac` command line. Each subcommand parses its arguments and calls
//! one library function; errors are printed as one line with a non-zero exit.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "vitac",
    version,
    about = "Visual-tactile fusion perception for robotic grasping"
)]
struct Cli {
    /// Hide progress bars.
    #[arg(long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job on the built-in simulator: simulate fruit grasping, validate,
    /// draw contact sheets and measure the non-sensor baselines.
    Quickstart {
        #[arg(long, default_value = "out/quickstart")]
        out: PathBuf,
        #[arg(long, default_value_t = 600)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Simulate a preset into a dataset folder.
    Simulate {
        /// fruit-grasp, fruit-grasp-extended, slip-taxel, slip-gelsight, grasp-outcome, material, bottle
        #[arg(long)]
        preset: String,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Validate a dataset and summarise it.
    Inspect {
        dir: PathBuf,
        /// Only read metadata (skip loading every frame and array).
        #[arg(long)]
        quick: bool,
    },
    /// Draw one episode as a contact sheet PNG.
    Show {
        dir: PathBuf,
        #[arg(long)]
        episode: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Episodes per second of the simulator, in memory and to disk.
    Simulate {
        #[arg(long, default_value = "fruit-grasp")]
        preset: String,
        #[arg(long, default_value_t = 200)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Scratch folder for the to-disk run (removed afterwards).
        #[arg(long, default_value = "out/bench")]
        scratch: PathBuf,
    },
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Quickstart {
            out,
            episodes,
            seed,
        } => {
            if episodes < 20 {
                bail!("--episodes must be at least 20 for a held-out evaluation, found {episodes}");
            }
            let data = out.join("fruit-grasp");
            if data.exists() {
                // A previous quick start's simulated data may be replaced; anything else is left alone.
                let ours = vitac::data::Dataset::open(&data)
                    .map(|d| d.info.provenance.generator.starts_with("vitac-sim"))
                    .unwrap_or(false);
                if !ours {
                    bail!("{} exists and is not a simulated quick-start dataset; remove it or pass another --out", data.display());
                }
                std::fs::remove_dir_all(&data).with_context(|| {
                    format!(
                        "{}: cannot replace the previous quick-start data",
                        data.display()
                    )
                })?;
            }
            let report = vitac::quickstart::run(&out, episodes, seed, cli.quiet)?;
            println!("{report}");
        }
        Command::Simulate {
            preset,
            episodes,
            seed,
            out,
        } => {
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let ds = vitac::simulate::simulate_dataset(&preset, episodes, seed, &out, cli.quiet)?;
            println!(
                "wrote {} episodes of {} to {}",
                ds.len(),
                preset,
                out.display()
            );
        }
        Command::Inspect { dir, quick } => {
            let report = vitac::inspect::inspect(&dir, !quick)?;
            println!("{report}");
            if !report.is_valid() {
                bail!(
                    "{}: {} of {} episodes are invalid",
                    dir.display(),
                    report.invalid_episodes(),
                    report.episodes
                );
            }
        }
        Command::Show { dir, episode, out } => {
            let ds = vitac::data::Dataset::open(&dir)?;
            let ep = ds.load(&episode)?;
            vitac::sheet::contact_sheet(&ep, &out)?;
            println!("wrote {}", out.display());
        }
        Command::Bench {
            what:
                BenchCommand::Simulate {
                    preset,
                    episodes,
                    seed,
                    scratch,
                },
        } => {
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            std::fs::create_dir_all(&scratch).with_context(|| {
                format!("{}: cannot create the scratch folder", scratch.display())
            })?;
            println!(
                "{}",
                vitac::simulate::bench_simulate(&preset, episodes, seed, &scratch)?
            );
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the chain of causes joined, no backtrace.
            let msg: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", msg.join(": "));
            ExitCode::FAILURE
        }
    }
}
