//! The `vitac` command line. Each subcommand parses its arguments and calls
//! one library function; errors are printed as one line with a non-zero exit.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use vitac::data::format::trials;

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
        /// Training epochs of the small STR-CMFNet, on fresh episodes each (0: baselines only).
        #[arg(long, default_value_t = 24)]
        epochs: usize,
        /// Model settings over the quick start's own, `KEY=VALUE`, repeatable
        /// (as `vitac train --set` takes them; `vitac models` lists the keys).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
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
    /// Import recordings into a dataset folder (README: "Your own recordings").
    Import {
        /// The source layout: `trials` (one folder per trial), `mcap` (one .mcap
        /// file per trial) or `calandra` (the "Feeling of Success" HDF5 files).
        #[arg(long, value_enum)]
        layout: ImportLayout,
        /// The recordings' folder.
        src: PathBuf,
        /// The layout file (default: SRC/vitac-layout.toml).
        #[arg(long)]
        layout_file: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Run a paper's table as its spec says (README: "Experiments"): every
    /// row trained with the same seeds on one split, resumable, compared.
    Experiment {
        /// A shipped experiment (see --list) or a spec file's path.
        name: Option<String>,
        /// List the shipped experiments.
        #[arg(long)]
        list: bool,
        /// Seeds a row (default: the spec's).
        #[arg(long)]
        seeds: Option<usize>,
        /// The spec's quick size: a check that it runs, in minutes.
        #[arg(long)]
        quick: bool,
        /// A dataset folder in place of the spec's simulated one.
        #[arg(long)]
        data: Option<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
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
        #[arg(long, value_enum, default_value_t = DeviceName::Cpu)]
        device: DeviceName,
    },
    /// Predict one episode folder (DATASET/episodes/ID) with a run: each head's
    /// class and probabilities (per window for windowed tasks), latency.
    Predict {
        run: PathBuf,
        episode: PathBuf,
        #[arg(long, value_enum, default_value_t = DeviceName::Cpu)]
        device: DeviceName,
    },
    /// What a run's model looked at in one episode (DATASET/episodes/ID): its
    /// attention maps painted on the camera and tactile frames (one PNG a map
    /// under OUT/layers/), the rollout where the model exposes every layer,
    /// a summary sheet OUT/sheet.png and the numbers in OUT/explain.json.
    Explain {
        run: PathBuf,
        episode: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Windowed tasks: the window ending nearest this time (seconds);
        /// default: the window the model is surest shows slip.
        #[arg(long)]
        at: Option<f64>,
        #[arg(long, value_enum, default_value_t = DeviceName::Cpu)]
        device: DeviceName,
    },
    /// Paired comparison of runs on one split: accuracy per row (mean and sd
    /// over seeds), the difference from a reference row with its 95 % interval,
    /// and McNemar's exact test.
    Compare {
        /// NAME=DIR[,DIR...]: a row and its runs, one per seed (a folder of
        /// `seed-N` runs counts as all of them); repeatable.
        #[arg(long = "row", required = true)]
        rows: Vec<String>,
        /// The row the others are compared with (default: the first).
        #[arg(long)]
        reference: Option<String>,
        /// The head to compare (default: each run's first).
        #[arg(long)]
        head: Option<String>,
        /// Also report this class's precision, recall and F1 (e.g. slip).
        #[arg(long)]
        class: Option<String>,
        /// Break accuracy down by a grouping of the test samples: object (the
        /// default), hardness, vision_quality (occlusion), tactile_quality; repeatable.
        #[arg(long = "by")]
        by: Vec<String>,
        /// Also write the table as FILE.md and FILE.csv.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// A logistic-regression baseline on the split a training run with the
    /// same flags would use (same --model for the labels, same --split-seed):
    /// writes its test predictions for `vitac compare`.
    Baseline {
        #[arg(long, value_enum)]
        features: BaselineName,
        #[command(flatten)]
        args: Box<TrainArgs>,
    },
    /// The models of the registry, their presets and tasks.
    Models,
    /// Writes a run's best weights as safetensors, in PyTorch's names and
    /// layouts (see `vitac::export`), and optionally a probe: two random
    /// inputs and the logits the model gives them.
    Export {
        run: PathBuf,
        #[arg(long)]
        safetensors: PathBuf,
        #[arg(long)]
        probe: Option<PathBuf>,
    },
    /// Benchmarks: `vitac bench --model NAME --preset P`, or `vitac bench simulate`.
    Bench {
        #[command(subcommand)]
        what: Option<BenchCommand>,
        #[arg(long)]
        model: Option<String>,
        /// One of the model's presets (default: its first).
        #[arg(long)]
        preset: Option<String>,
        /// Inference runs at batch 1 (at least 50).
        #[arg(long, default_value_t = 60)]
        runs: usize,
        /// Training steps at batch 8 (the median is reported).
        #[arg(long, default_value_t = 10)]
        train_steps: usize,
        #[arg(long, value_enum, default_value_t = DeviceName::Cpu)]
        device: DeviceName,
    },
}

/// Layouts of `vitac import`.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum ImportLayout {
    /// One folder per trial: frame folders, CSV / .npy series, a labels CSV.
    Trials,
    /// One MCAP (rosbag2) file per trial, streams by topic; the same layout
    /// file, with `recording = "mcap"` implied.
    Mcap,
    /// The Calandra et al. 2017 grasp-outcome HDF5 files (SRC: one .h5 or a
    /// folder of them); no layout file.
    Calandra,
}

/// Optimisers of `--optimizer`.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum OptimizerName {
    Adamw,
    Sgd,
}

/// Compute devices (GPU backends need the matching Cargo feature).
#[derive(Clone, Copy, Debug, ValueEnum)]
enum DeviceName {
    Cpu,
    Vulkan,
    Cuda,
}

impl DeviceName {
    fn device(self) -> Result<vitac::models::burn::tensor::Device> {
        let name = match self {
            DeviceName::Cpu => "cpu",
            DeviceName::Vulkan => "vulkan",
            DeviceName::Cuda => "cuda",
        };
        Ok(vitac::models::device::by_name(name)?)
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum OnOff {
    On,
    Off,
}

impl OnOff {
    fn json(self) -> &'static str {
        match self {
            OnOff::On => "true",
            OnOff::Off => "false",
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum SelectBy {
    ValLoss,
    ValAccuracy,
    ValMacroF1,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum SplitBy {
    /// Stratified by the first head's label (or --split-head).
    Stratified,
    /// Whole objects held out (--val-objects, --test-objects).
    HeldOutObjects,
    /// Every object in every part.
    WithinObject,
}

#[derive(clap::Args)]
struct TrainArgs {
    /// A model of the registry (see `vitac models`).
    #[arg(long, default_value = "str-cmfnet")]
    model: String,
    /// One of the model's presets (default: its first; see `vitac models`).
    #[arg(long)]
    preset: Option<String>,
    /// Set a model config field: `--set key=value`, repeatable, applied in
    /// order (dotted keys reach nested fields; values are JSON or a string).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    settings: Vec<String>,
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
    /// With --sim: fresh training episodes every epoch after the first
    /// (validation and test keep the fixed ones)
    #[arg(long)]
    online: bool,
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
    /// Seed of the train / val / test split (default: --seed). Fix it to
    /// compare seeds or models on one split (`vitac compare`).
    #[arg(long)]
    split_seed: Option<u64>,
    /// Continue the run in --out from its last checkpoint (with --seeds, each
    /// seed's; a seed not begun yet starts).
    #[arg(long)]
    resume: bool,
    /// Start from another run's weights (what matches is loaded, the rest re-initialised).
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Pretrained weights for one part of the model, `PART=FILE.safetensors`
    /// (repeatable; e.g. `vision_encoder=resnet18.safetensors`: PyTorch's
    /// names, torchvision's ResNet layout understood; see `vitac::weights`).
    #[arg(long)]
    init_weights: Vec<vitac::weights::PartWeights>,
    /// Alias for `--set window=...`: exploration (the paper) or through-lift.
    #[arg(long)]
    window: Option<String>,
    /// Alias for `--set frm=...`: full, time-only, space-only, off.
    #[arg(long)]
    frm: Option<String>,
    /// Alias for `--set cross_attention=true|false`.
    #[arg(long)]
    cross_attn: Option<OnOff>,
    /// Alias for `--set frame_delta=true|false`.
    #[arg(long)]
    frame_delta: Option<OnOff>,
    /// Alias for `--set time_pooling=...`: mean or per-frame.
    #[arg(long)]
    time_pooling: Option<String>,
    /// Alias for `--set fusion_layers=N`.
    #[arg(long)]
    fusion_layers: Option<usize>,
    /// Alias for `--set modality=...`: both, vision or tactile.
    #[arg(long)]
    modality: Option<String>,
    /// Alias for `--set force_params=2`: feed the gripper width too (fruit-grasp-extended).
    #[arg(long)]
    with_width: bool,
    #[arg(long)]
    no_augment: bool,
    /// Flip tactile frames with the camera in augmentation (off, the default:
    /// camera only, keeping GelSight shading physical).
    #[arg(long, value_enum)]
    tactile_flip: Option<OnOff>,
    /// Stop after this many epochs without a better validation figure (0: never).
    #[arg(long)]
    patience: Option<usize>,
    /// The optimiser (default: the model's recommendation, else AdamW).
    #[arg(long, value_enum)]
    optimizer: Option<OptimizerName>,
    /// SGD's momentum.
    #[arg(long, default_value_t = 0.9)]
    momentum: f64,
    /// A stage of a staged schedule, `EPOCHS,LR[,frozen=PART+PART][,copy=FROM>TO+...]`,
    /// repeatable, run in order at a constant lr each (e.g. VTFSA's
    /// `--stage 10,1e-3,frozen=encoders --stage 10,1e-4,frozen=fusion
    /// --stage 10,1e-5`); `copy` copies one part's weights into another
    /// when the stage starts (VTN: `copy=vision_judger.cnn>vision_branch`);
    /// --epochs becomes their sum, and patience counts within the last stage.
    #[arg(long = "stage")]
    stages: Vec<vitac::train::Stage>,
    /// What picks the best checkpoint (default: the model's recommendation,
    /// else val-loss).
    #[arg(long, value_enum)]
    select: Option<SelectBy>,
    /// The head whose figures select the checkpoint (default: the total loss, or the first head's accuracy).
    #[arg(long)]
    select_head: Option<String>,
    /// How episodes are split into train / val / test.
    #[arg(long, value_enum, default_value_t = SplitBy::Stratified)]
    split: SplitBy,
    /// The head whose episode labels stratify the split (default: the first).
    #[arg(long)]
    split_head: Option<String>,
    #[arg(long, default_value_t = 0.15)]
    val_fraction: f64,
    #[arg(long, default_value_t = 0.2)]
    test_fraction: f64,
    #[arg(long, default_value_t = 1)]
    val_objects: usize,
    #[arg(long, default_value_t = 2)]
    test_objects: usize,
    /// Compute device.
    #[arg(long, value_enum, default_value_t = DeviceName::Cpu)]
    device: DeviceName,
}

impl TrainArgs {
    /// The alias flags as `--set` settings, before the explicit ones.
    fn settings(&self) -> Vec<String> {
        let mut v = Vec::new();
        let mut push = |key: &str, value: Option<String>| {
            if let Some(value) = value {
                v.push(format!("{key}={value}"));
            }
        };
        push("window", self.window.clone());
        push("frm", self.frm.clone());
        push("cross_attention", self.cross_attn.map(|o| o.json().into()));
        push("frame_delta", self.frame_delta.map(|o| o.json().into()));
        push("time_pooling", self.time_pooling.clone());
        push("fusion_layers", self.fusion_layers.map(|n| n.to_string()));
        push("modality", self.modality.clone());
        push("force_params", self.with_width.then(|| "2".to_string()));
        v.extend(self.settings.iter().cloned());
        v
    }
}

#[derive(Subcommand)]
enum BenchCommand {
    /// VTFSA's fusion self-attention alone (default: the paper's 7 x 7 maps),
    /// at inference and in training, with its memory.
    Attention {
        /// Positions N (7 x 7 visual cells times 7 x 7 tactile cells: 2401).
        #[arg(long, default_value_t = 2401)]
        positions: usize,
        #[arg(long, default_value_t = 1024)]
        channels: usize,
        #[arg(long, default_value_t = 32)]
        key_channels: usize,
        /// Memory for one chunk of scores, MiB.
        #[arg(long, default_value_t = 256)]
        budget_mib: usize,
        #[arg(long, value_delimiter = ',', default_value = "1,64")]
        batch: Vec<usize>,
    },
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
            set,
        } => {
            if episodes < 40 {
                bail!(
                    "--episodes must be at least 40 for train / val / test parts, found {episodes}"
                );
            }
            let report = vitac::quickstart::run(
                &out,
                &vitac::quickstart::QuickstartOptions {
                    episodes,
                    seed,
                    epochs,
                    settings: set,
                },
                cli.quiet,
            )?;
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
        Command::Import {
            layout,
            src,
            layout_file,
            out,
        } => {
            let pb = vitac::progress::bar(0, "import", cli.quiet);
            let progress = |done: usize, total: usize| {
                pb.set_length(total as u64);
                pb.set_position(done as u64);
            };
            let summary = match layout {
                ImportLayout::Calandra => {
                    if layout_file.is_some() {
                        bail!("--layout calandra takes no --layout-file: the layout is the dataset's own");
                    }
                    vitac::data::format::calandra::import(&src, &out, progress)?
                }
                ImportLayout::Trials | ImportLayout::Mcap => {
                    let file = layout_file.unwrap_or_else(|| src.join(trials::LAYOUT_FILE));
                    let mut spec = trials::TrialsLayout::read(&file)?;
                    if let ImportLayout::Mcap = layout {
                        spec.recording = trials::Recording::Mcap;
                    }
                    trials::import(&src, &spec, &out, progress)?
                }
            };
            pb.finish_and_clear();
            let streams: Vec<String> = summary
                .streams
                .iter()
                .map(|s| format!("{} ({})", s.name, s.kind.name()))
                .collect();
            println!(
                "wrote {} episodes of {} classes, streams {}, to {}",
                summary.episodes,
                summary.classes.len(),
                streams.join(", "),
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
            what,
            model,
            preset,
            runs,
            train_steps,
            device,
        } => bench(what, model, preset, runs, train_steps, device)?,
        Command::Compare {
            rows,
            reference,
            head,
            class,
            by,
            out,
        } => compare(
            &rows,
            reference,
            head.as_deref(),
            class.as_deref(),
            &by,
            out,
        )?,
        Command::Baseline { features, args } => baseline(features, *args, cli.quiet)?,
        Command::Models => list_models()?,
        Command::Export {
            run,
            safetensors,
            probe,
        } => {
            let e = vitac::export::export_safetensors(&run, &safetensors, probe.as_deref())?;
            println!(
                "{}: {} ({} tensors, {} parameters){}",
                safetensors.display(),
                e.model,
                e.tensors,
                e.parameters,
                probe
                    .map(|p| format!("; probe {}", p.display()))
                    .unwrap_or_default()
            );
        }
        Command::Train(a) => train(*a, cli.quiet)?,
        Command::Experiment {
            name,
            list,
            seeds,
            quick,
            data,
            out,
        } => match (list, name) {
            (true, _) | (_, None) => list_experiments()?,
            (false, Some(name)) => {
                let out = out.context("--out DIR: where the experiment's runs and table go")?;
                let plan = vitac::experiment::Plan {
                    out,
                    seeds,
                    quick,
                    data,
                };
                experiment(&name, &plan, cli.quiet)?
            }
        },
        Command::Eval {
            run,
            data,
            all,
            device,
        } => {
            let device = device.device()?;
            let source = vitac::train::Source::Disk(vitac::data::Dataset::open(&data)?);
            let part = if all {
                vitac::eval::EvalPart::All
            } else {
                vitac::eval::EvalPart::Test
            };
            let m = vitac::eval::evaluate(&run, &source, part, &device)?;
            println!("{}", vitac::report::heads_markdown(&m));
        }
        Command::Predict {
            run,
            episode,
            device,
        } => predict(&run, &episode, device)?,
        Command::Explain {
            run,
            episode,
            out,
            at,
            device,
        } => explain(&run, &episode, &out, at, device)?,
    }
    Ok(())
}

/// The dataset and episode of an episode folder `DATASET/episodes/ID`.
fn open_episode(episode: &std::path::Path) -> Result<(vitac::data::Dataset, vitac::data::Episode)> {
    let id = episode
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .ok_or_else(|| anyhow::anyhow!("{}: not an episode folder", episode.display()))?;
    let root = episode
        .parent()
        .and_then(|p| p.parent())
        .ok_or_else(|| anyhow::anyhow!("{}: expected DATASET/episodes/ID", episode.display()))?;
    let ds = vitac::data::Dataset::open(root)?;
    let ep = ds.load(&id)?;
    Ok((ds, ep))
}

/// `vitac explain RUN DATASET/episodes/ID --out DIR`.
fn explain(
    run: &std::path::Path,
    episode: &std::path::Path,
    out: &std::path::Path,
    at: Option<f64>,
    device: DeviceName,
) -> Result<()> {
    use vitac::explain::{explain_episode, write, Pick};
    let device = device.device()?;
    let (ds, ep) = open_episode(episode)?;
    let pick = at.map_or(Pick::Surest, Pick::EndingAt);
    let e = explain_episode(run, &ep, &ds.info.classes, pick, &device)?;
    let written = write(&e, out)?;
    for h in &e.heads {
        println!(
            "episode {} [{:.2}, {:.2}] s: {} {} ({:.2})",
            e.episode,
            e.span.0,
            e.span.1,
            h.head,
            h.classes[h.predicted],
            h.probabilities[h.predicted]
        );
    }
    println!(
        "{} rollout rows, {} Grad-CAM rows, {} feature rows, {} attention maps painted{}; sheet {}, numbers {}",
        e.rollout.len(),
        e.cam.len(),
        e.features.len(),
        written.layers.len(),
        if e.unplaced.is_empty() {
            String::new()
        } else {
            format!(
                " ({} not placed: {})",
                e.unplaced.len(),
                e.unplaced.join(", ")
            )
        },
        written.sheet.display(),
        written.numbers.display()
    );
    Ok(())
}

/// `vitac train`'s flags alone, as an experiment's rows give them.
#[derive(Parser)]
#[command(name = "vitac train")]
struct TrainLine {
    #[command(flatten)]
    args: TrainArgs,
}

fn list_experiments() -> Result<()> {
    for (name, text) in vitac::experiment::SPECS {
        let s = vitac::experiment::Spec::parse(text, name)?;
        println!("{name:<19} {}", s.title);
        println!(
            "{:<19} {} rows; --quick {}; full {}",
            "",
            s.rows.len(),
            s.budget.quick,
            s.budget.full
        );
    }
    Ok(())
}

fn experiment(name: &str, plan: &vitac::experiment::Plan, quiet: bool) -> Result<()> {
    let spec = vitac::experiment::Spec::named(name)?;
    let to_err = |e: String| vitac::train::TrainError::Invalid(e);
    let parse = |args: &[String]| {
        TrainLine::try_parse_from(std::iter::once("train".to_string()).chain(args.iter().cloned()))
            .map_err(|e| {
                to_err(format!(
                    "experiment {}: a row's flags: {}",
                    spec.name,
                    e.to_string().trim()
                ))
            })
    };
    let model_of = |flags: &[String]| {
        // Only the model is read: the row's folder is not needed for it.
        let with_out = [flags, &["--out".to_string(), ".".to_string()]].concat();
        let cfg = parse(&with_out)?
            .args
            .config()
            .map_err(|e| to_err(format!("{e:#}")))?;
        serde_json::to_value(&cfg.model).map_err(|e| to_err(e.to_string()))
    };
    let outcome = vitac::experiment::run(&spec, plan, quiet, model_of, |args, source| {
        let line = parse(args)?;
        if !quiet {
            eprintln!("experiment {}: vitac train {}", spec.name, args.join(" "));
        }
        train_on(line.args, source, quiet).map_err(|e| to_err(format!("{e:#}")))
    })?;
    let table = std::fs::read_to_string(&outcome.table)
        .with_context(|| outcome.table.display().to_string())?;
    print!("{table}");
    println!(
        "trained {} rows, kept {} finished; wrote {} (.csv, .png)",
        outcome.trained.len(),
        outcome.skipped.len(),
        outcome.table.display()
    );
    Ok(())
}

/// `vitac bench simulate` or `vitac bench --model NAME`.
fn bench(
    what: Option<BenchCommand>,
    model: Option<String>,
    preset: Option<String>,
    runs: usize,
    train_steps: usize,
    device: DeviceName,
) -> Result<()> {
    if let Some(BenchCommand::Simulate {
        preset,
        episodes,
        seed,
        scratch,
    }) = what
    {
        if episodes == 0 {
            bail!("--episodes must be at least 1");
        }
        std::fs::create_dir_all(&scratch)
            .with_context(|| format!("{}: cannot create the scratch folder", scratch.display()))?;
        println!(
            "{}",
            vitac::simulate::bench_simulate(&preset, episodes, seed, &scratch)?
        );
        return Ok(());
    }
    let device = device.device()?;
    if let Some(BenchCommand::Attention {
        positions,
        channels,
        key_channels,
        budget_mib,
        batch,
    }) = what
    {
        if positions == 0
            || channels == 0
            || key_channels == 0
            || budget_mib == 0
            || batch.contains(&0)
        {
            bail!("positions, channels, key channels, budget and batch sizes must be positive");
        }
        println!(
            "{}",
            vitac::bench::bench_attention(
                positions,
                channels,
                key_channels,
                budget_mib,
                &batch,
                &device
            )?
        );
        return Ok(());
    }
    let Some(model) = model else {
        bail!("pass --model NAME (e.g. str-cmfnet), or `vitac bench simulate`")
    };
    if runs < 50 {
        bail!("--runs must be at least 50 for a p99, found {runs}");
    }
    let preset = default_preset(&model, preset)?;
    println!(
        "{}",
        vitac::bench::bench_model(&model, &preset, runs, train_steps, &device)?
    );
    Ok(())
}

/// `vitac models`: every model, its presets, their inputs and heads.
fn list_models() -> Result<()> {
    for &name in vitac::models::MODELS {
        println!("{name}");
        let presets = vitac::models::ModelConfig::presets_of(name)?;
        if let Some(parts) = presets
            .first()
            .map(|(_, c)| c.parts())
            .filter(|p| !p.is_empty())
        {
            println!("  parts a --stage can freeze: {}", parts.join(", "));
        }
        for (preset, cfg) in presets {
            let task = cfg.task();
            println!(
                "  --preset {preset:<12} inputs: {}; heads: {}",
                task.inputs_summary(),
                task.heads_summary()
            );
        }
    }
    Ok(())
}

/// `vitac predict RUN DATASET/episodes/ID`: each head's class and probabilities per sample.
fn predict(run: &std::path::Path, episode: &std::path::Path, device: DeviceName) -> Result<()> {
    let device = device.device()?;
    let (ds, ep) = open_episode(episode)?;
    let id = &ep.id;
    for p in vitac::eval::predict_episode(run, &ep, &ds.info.classes, &device)? {
        let names: Vec<String> = p
            .heads
            .iter()
            .map(|h| format!("{} {}", h.head, h.classes[h.predicted]))
            .collect();
        println!(
            "episode {id} [{:.3}, {:.3}] s: {} (forward {:.2} ms at batch 1)",
            p.span.0,
            p.span.1,
            names.join(", "),
            1e3 * p.latency
        );
        for h in &p.heads {
            for (c, pr) in h.classes.iter().zip(&h.probabilities) {
                println!("  {:<12} {c:<12} {:.3}", h.head, pr);
            }
        }
    }
    Ok(())
}

/// `preset`, or the model's first preset.
fn default_preset(model: &str, preset: Option<String>) -> Result<String> {
    match preset {
        Some(p) => Ok(p),
        None => Ok(vitac::models::ModelConfig::presets_of(model)?
            .first()
            .map(|(n, _)| n.to_string())
            .unwrap_or_default()),
    }
}

impl TrainArgs {
    /// The run's definition: the model preset with the settings applied, and the recipe flags.
    fn config(&self) -> Result<vitac::train::TrainConfig> {
        use vitac::train::{Selection, SplitKind};
        let a = self;
        let preset = default_preset(&a.model, a.preset.clone())?;
        let mut model = vitac::models::ModelConfig::preset(&a.model, &preset)?;
        vitac::runs::apply_settings(&mut model, &a.settings())?;
        let mut cfg = vitac::train::TrainConfig::new(model);
        cfg.seed = a.seed;
        cfg.split_seed = a.split_seed;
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
        match a.optimizer {
            Some(OptimizerName::Adamw) => cfg.optimizer = vitac::train::OptimizerKind::AdamW,
            Some(OptimizerName::Sgd) => {
                cfg.optimizer = vitac::train::OptimizerKind::Sgd {
                    momentum: a.momentum,
                }
            }
            None => {}
        }
        if !a.stages.is_empty() {
            cfg.stages = a.stages.clone();
            cfg.epochs = cfg.stages.iter().map(|st| st.epochs).sum();
        }
        if let Some(select) = a.select {
            cfg.selection = match select {
                SelectBy::ValLoss => Selection::ValLoss,
                SelectBy::ValAccuracy => Selection::ValAccuracy,
                SelectBy::ValMacroF1 => Selection::ValMacroF1,
            };
        }
        cfg.select_head = a.select_head.clone();
        cfg.split = match a.split {
            SplitBy::Stratified => SplitKind::Stratified {
                head: a.split_head.clone(),
                val: a.val_fraction,
                test: a.test_fraction,
            },
            SplitBy::HeldOutObjects => SplitKind::HeldOutObjects {
                val_objects: a.val_objects,
                test_objects: a.test_objects,
            },
            SplitBy::WithinObject => SplitKind::WithinObject {
                val: a.val_fraction,
                test: a.test_fraction,
            },
        };
        if let (Some(aug), Some(flip)) = (cfg.augment.as_mut(), a.tactile_flip) {
            aug.flip_tactile = matches!(flip, OnOff::On);
        }
        if a.no_augment {
            cfg.augment = None;
        }
        cfg.validate().map_err(anyhow::Error::msg)?;
        Ok(cfg)
    }
}

fn compare(
    rows: &[String],
    reference: Option<String>,
    head: Option<&str>,
    class: Option<&str>,
    by: &[String],
    out: Option<PathBuf>,
) -> Result<()> {
    let rows = rows
        .iter()
        .map(|r| vitac::compare::Row::parse(r))
        .collect::<Result<Vec<_>, _>>()?;
    let reference = reference.unwrap_or_else(|| rows[0].name.clone());
    let mut table = vitac::compare::compare(&rows, &reference, head, class)?;
    if !by.is_empty() {
        table.breakdowns = by.to_vec();
    }
    let md = table.markdown();
    print!("{md}");
    if let Some(out) = out {
        for (ext, text) in [("md", md), ("csv", table.csv())] {
            let path = out.with_extension(ext);
            std::fs::write(&path, text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
    }
    Ok(())
}

impl TrainArgs {
    /// Where the episodes come from.
    fn data(&self) -> Result<vitac::runs::DataSpec> {
        let a = self;
        if a.online && a.sim.is_none() {
            bail!("--online draws fresh simulated episodes; it needs --sim PRESET");
        }
        Ok(match (&a.data, &a.sim) {
            (Some(d), None) => vitac::runs::DataSpec::Folder(d.clone()),
            (None, Some(p)) => vitac::runs::DataSpec::Sim {
                preset: p.clone(),
                episodes: a.episodes,
                seed: a.sim_seed,
                online: a.online,
            },
            _ => bail!("pass --data DIR or --sim PRESET"),
        })
    }
}

/// The logistic-regression baselines, by what they read.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum BaselineName {
    /// Force threshold and gripper width.
    Force,
    /// Force parameters and object id.
    ForceObject,
    /// + hand-made tactile statistics per frame (a reference).
    TactileStatistics,
    /// + the hidden friction, size and stiffness (an upper reference).
    HiddenTruth,
}

fn baseline(features: BaselineName, a: TrainArgs, quiet: bool) -> Result<()> {
    use vitac::baselines::BaselineFeatures as F;
    let features = match features {
        BaselineName::Force => F::Force,
        BaselineName::ForceObject => F::ForceAndObject,
        BaselineName::TactileStatistics => F::ForceObjectAndTactile,
        BaselineName::HiddenTruth => F::ForceObjectAndRevealed,
    };
    let cfg = a.config()?;
    let source = vitac::runs::load_source(&a.data()?, quiet)?;
    let acc = vitac::runs::baseline_run(&cfg, &source, features, &a.out)?;
    println!(
        "{}: baseline {features:?}, test accuracy {:.1} %; predictions in {}",
        a.out.display(),
        100.0 * acc,
        vitac::train::RunDir::new(&a.out)
            .test_predictions()
            .display()
    );
    Ok(())
}

fn train(a: TrainArgs, quiet: bool) -> Result<()> {
    let source = vitac::runs::load_source(&a.data()?, quiet)?;
    train_on(a, &source, quiet)
}

/// `vitac train` on episodes already loaded (an experiment's rows share them).
fn train_on(a: TrainArgs, source: &vitac::train::Source, quiet: bool) -> Result<()> {
    let device = a.device.device()?;
    let cfg = a.config()?;
    let opts = vitac::train::TrainOptions {
        resume: a.resume,
        init_from: a.init_from.clone(),
        init_weights: a.init_weights.clone(),
        quiet,
        stop_after: None,
        device: Some(device),
    };
    let outcomes = vitac::runs::train_seeds(&cfg, source, &a.out, a.seeds, &opts)?;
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
            Some(heads) => {
                let figures: Vec<String> = heads
                    .iter()
                    .map(|h| {
                        format!(
                            "{}{}test accuracy {:.1} %, macro F1 {:.1} %",
                            if heads.len() > 1 { h.head.as_str() } else { "" },
                            if heads.len() > 1 { ": " } else { "" },
                            100.0 * h.metrics.accuracy,
                            100.0 * h.metrics.macro_f1
                        )
                    })
                    .collect();
                println!(
                    "{}: {} epochs (best {}), {}; report {}",
                    o.run_dir.display(),
                    o.history.len(),
                    o.best_epoch,
                    figures.join("; "),
                    vitac::train::RunDir::new(&o.run_dir).report().display()
                )
            }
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
    let cli = Cli::parse();
    vitac::memory::keep_freed_memory();
    // Every command runs on a worker of the pool the CPU backend uses (see `vitac::threads`).
    match vitac::threads::on_pool(|| run(cli)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the chain of causes joined, no backtrace.
            let msg: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", msg.join(": "));
            ExitCode::FAILURE
        }
    }
}
