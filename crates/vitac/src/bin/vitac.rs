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
    /// The main job on the built-in simulator: simulate fruit grasping, train the
    /// small STR-CMFNet, and compare it with the non-sensor baselines on held-out episodes.
    Quickstart {
        #[arg(long, default_value = "out/quickstart")]
        out: PathBuf,
        #[arg(long, default_value_t = 1500)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Training epochs of the small STR-CMFNet (0: baselines only).
        #[arg(long, default_value_t = 10)]
        epochs: usize,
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
    /// Train a model (STR-CMFNet) on a dataset folder or on the simulator in memory.
    Train(Box<TrainArgs>),
    /// Evaluate a run's best checkpoint: its test split of DATA, or every episode with --all.
    Eval {
        run: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        all: bool,
    },
    /// Predict one episode folder (DATASET/episodes/ID) with a run: class, probabilities, latency.
    Predict { run: PathBuf, episode: PathBuf },
    /// Benchmarks: `vitac bench --model NAME --preset P`, or `vitac bench simulate`.
    Bench {
        #[command(subcommand)]
        what: Option<BenchCommand>,
        #[arg(long)]
        model: Option<String>,
        #[arg(long, default_value = "small")]
        preset: String,
        /// Inference runs at batch 1 (at least 50).
        #[arg(long, default_value_t = 60)]
        runs: usize,
    },
}

#[derive(clap::Args)]
struct TrainArgs {
    #[arg(long, default_value = "str-cmfnet")]
    model: String,
    /// Model preset: paper, small or micro.
    #[arg(long, default_value = "small")]
    preset: String,
    /// A dataset folder (vitac format).
    #[arg(long, conflicts_with = "sim")]
    data: Option<PathBuf>,
    /// A simulator preset, simulated in memory.
    #[arg(long)]
    sim: Option<String>,
    #[arg(long, default_value_t = 600)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    sim_seed: u64,
    /// Run folder.
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train K runs with seeds seed..seed+K and report mean and standard deviation.
    #[arg(long, default_value_t = 1)]
    seeds: usize,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Start from another run's weights (what matches is loaded, the rest re-initialised).
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Input window: exploration (the paper) or through-lift (shows the outcome; for contrast only).
    #[arg(long, default_value = "exploration")]
    window: String,
    /// FRM ablation: full, time-only, space-only, off.
    #[arg(long)]
    frm: Option<String>,
    /// Cross-attention: on or off.
    #[arg(long)]
    cross_attn: Option<String>,
    /// Embed each frame's change since the clip's first frame: on or off (preset default).
    #[arg(long)]
    frame_delta: Option<String>,
    /// How the head sees time: mean or per-frame (preset default).
    #[arg(long)]
    time_pooling: Option<String>,
    /// FRM + cross-attention layers (2, 4 or 6).
    #[arg(long)]
    fusion_layers: Option<usize>,
    /// both, vision or tactile.
    #[arg(long)]
    modality: Option<String>,
    /// Feed the gripper width as a second force parameter (fruit-grasp-extended).
    #[arg(long)]
    with_width: bool,
    #[arg(long)]
    no_augment: bool,
    /// Stop after this many epochs without a better validation figure (0: never).
    #[arg(long)]
    patience: Option<usize>,
    /// What picks the best checkpoint: val-loss (default) or val-accuracy.
    #[arg(long, default_value = "val-loss")]
    select: String,
    /// Compute device: cpu, vulkan or cuda (GPU backends need the matching Cargo feature).
    #[arg(long, default_value = "cpu")]
    device: String,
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
            epochs,
        } => {
            if episodes < 40 {
                bail!(
                    "--episodes must be at least 40 for train / val / test parts, found {episodes}"
                );
            }
            let report = vitac::quickstart::run(&out, episodes, seed, epochs, cli.quiet)?;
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
                Some(BenchCommand::Simulate {
                    preset,
                    episodes,
                    seed,
                    scratch,
                }),
            ..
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
        Command::Bench {
            what: None,
            model,
            preset,
            runs,
        } => {
            let Some(model) = model else {
                bail!("pass --model NAME (e.g. str-cmfnet), or `vitac bench simulate`")
            };
            if runs < 50 {
                bail!("--runs must be at least 50 for a p99, found {runs}");
            }
            println!("{}", vitac::bench::bench_model(&model, &preset, runs, 5)?);
        }
        Command::Train(a) => train(*a, cli.quiet)?,
        Command::Eval { run, data, all } => {
            let source = vitac::train::Source::Disk(vitac::data::Dataset::open(&data)?);
            let part = if all {
                vitac::eval::EvalPart::All
            } else {
                vitac::eval::EvalPart::Test
            };
            let m = vitac::eval::evaluate(&run, &source, part)?;
            println!("{}", vitac::report::metrics_markdown(&m));
        }
        Command::Predict { run, episode } => {
            let id = episode
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .ok_or_else(|| anyhow::anyhow!("{}: not an episode folder", episode.display()))?;
            let root = episode.parent().and_then(|p| p.parent()).ok_or_else(|| {
                anyhow::anyhow!("{}: expected DATASET/episodes/ID", episode.display())
            })?;
            let ds = vitac::data::Dataset::open(root)?;
            let ep = ds.load(&id)?;
            let p = vitac::eval::predict_episode(&run, &ep, &ds.info.classes)?;
            println!(
                "episode {id}: {} (forward {:.2} ms at batch 1)",
                p.classes[p.predicted],
                1e3 * p.latency
            );
            for (c, pr) in p.classes.iter().zip(&p.probabilities) {
                println!("  {c:<12} {:.3}", pr);
            }
        }
    }
    Ok(())
}

/// The value of `--flag` among `options` (None when the flag is absent), or
/// an error naming the choices.
fn choice<T: Copy>(flag: &str, value: Option<&str>, options: &[(&str, T)]) -> Result<Option<T>> {
    let Some(s) = value else { return Ok(None) };
    if let Some((_, v)) = options.iter().find(|(name, _)| *name == s) {
        return Ok(Some(*v));
    }
    let names: Vec<&str> = options.iter().map(|(name, _)| *name).collect();
    let expected = match names.split_last() {
        Some((last, [])) => last.to_string(),
        Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
        None => String::new(),
    };
    bail!("--{flag} {s}: expected {expected}")
}

fn train(a: TrainArgs, quiet: bool) -> Result<()> {
    use vitac::models::models::str_cmfnet::{FrmMode, Modality, TimePooling};
    let device = vitac::models::device::by_name(&a.device)?;
    let data = match (&a.data, &a.sim) {
        (Some(d), None) => vitac::runs::DataSpec::Folder(d.clone()),
        (None, Some(p)) => vitac::runs::DataSpec::Sim {
            preset: p.clone(),
            episodes: a.episodes,
            seed: a.sim_seed,
        },
        _ => bail!("pass --data DIR or --sim PRESET"),
    };
    let window = vitac::batch::WindowName::parse(&a.window).ok_or_else(|| {
        anyhow::anyhow!(
            "--window {}: expected exploration or through-lift",
            a.window
        )
    })?;
    let frm = choice(
        "frm",
        a.frm.as_deref(),
        &[
            ("full", FrmMode::Full),
            ("time-only", FrmMode::TimeOnly),
            ("space-only", FrmMode::SpaceOnly),
            ("off", FrmMode::Off),
        ],
    )?;
    let on_off = [("on", true), ("off", false)];
    let cross = choice("cross-attn", a.cross_attn.as_deref(), &on_off)?;
    let frame_delta = choice("frame-delta", a.frame_delta.as_deref(), &on_off)?;
    let time_pooling = choice(
        "time-pooling",
        a.time_pooling.as_deref(),
        &[
            ("mean", TimePooling::Mean),
            ("per-frame", TimePooling::PerFrame),
        ],
    )?;
    let modality = choice(
        "modality",
        a.modality.as_deref(),
        &[
            ("both", Modality::Both),
            ("vision", Modality::Vision),
            ("tactile", Modality::Tactile),
        ],
    )?;
    let mut model = vitac::models::ModelConfig::preset(&a.model, &a.preset)?;
    vitac::runs::Ablation {
        frm,
        cross_attention: cross,
        fusion_layers: a.fusion_layers,
        modality,
        shared_qkv: None,
        frame_delta,
        time_pooling,
    }
    .apply(&mut model);
    let task = vitac::runs::task_for(&model, window, if a.with_width { 2 } else { 1 });
    let mut cfg = vitac::train::TrainConfig::new(model, task);
    cfg.seed = a.seed;
    if let Some(v) = a.epochs {
        cfg.epochs = v;
    }
    if let Some(v) = a.lr {
        cfg.lr = v;
    }
    if let Some(v) = a.batch {
        cfg.batch_size = v;
    }
    if let Some(v) = a.patience {
        cfg.patience = v;
    }
    if let Some(v) = choice(
        "select",
        Some(a.select.as_str()),
        &[
            ("val-loss", vitac::train::Selection::ValLoss),
            ("val-accuracy", vitac::train::Selection::ValAccuracy),
        ],
    )? {
        cfg.selection = v;
    }
    if a.no_augment {
        cfg.augment = None;
    }
    let source = vitac::runs::load_source(&data, quiet)?;
    let opts = vitac::train::TrainOptions {
        resume: a.resume,
        init_from: a.init_from.clone(),
        quiet,
        stop_after: None,
        device: Some(device),
    };
    let outcomes = vitac::runs::train_seeds(&cfg, &source, &a.out, a.seeds, &opts)?;
    for o in &outcomes {
        if let Some(r) = &o.init_report {
            println!(
                "initialised from {}: loaded {} tensors, re-initialised {}: {}",
                r.from,
                r.loaded.len(),
                r.reinitialised.len(),
                r.reinitialised.join(", ")
            );
        }
        match &o.test {
            Some(m) => println!(
                "{}: {} epochs (best {}), test accuracy {:.1} %, macro F1 {:.1} %; report {}",
                o.run_dir.display(),
                o.history.len(),
                o.best_epoch,
                100.0 * m.accuracy,
                100.0 * m.macro_f1,
                o.run_dir.join("report.md").display()
            ),
            None => println!(
                "{}: stopped after epoch {}; continue with --resume",
                o.run_dir.display(),
                o.history.len()
            ),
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
