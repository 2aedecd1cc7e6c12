//! The `pd-viewer` process: its subcommands and what each runs, so that
//! `main.rs` only parses them and reports the outcome.

use std::path::PathBuf;

use clap::{Args as ClapArgs, Parser, Subcommand};
use pd_protocol::RunId;
use pd_sim::Suite;

use crate::{Output, Recording, ViewerConfig, ViewerError};

#[derive(Parser)]
#[command(
    name = "pd-viewer",
    version,
    about = "Logs a Prompt Diffuser run's telemetry to Rerun, or reads a recording back"
)]
pub struct ViewerArgs {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Subscribes to a run's rollout, episode, denoise and latency channels
    /// and logs them to Rerun until SIGINT or SIGTERM. Frames it cannot keep
    /// up with are dropped and counted; the run never waits for it.
    Record(Record),
    /// Logs training curves, JSON lines `{"step": N, "values": {"NAME": VALUE}}`
    /// on stdin, as the series train/NAME until stdin closes.
    Curves {
        /// The recording's name.
        #[arg(long, default_value = "training")]
        name: String,
        #[command(flatten)]
        output: OutputArgs,
    },
    /// Prints what an .rrd recording holds: every entity with its rows,
    /// timelines and components (as JSON with --json).
    Inspect {
        file: PathBuf,
        #[arg(long)]
        json: bool,
        /// Print only the first and last time on this timeline (e.g. step), as `MIN MAX`.
        #[arg(long, value_name = "TIMELINE", conflicts_with = "json")]
        range: Option<String>,
    },
}

#[derive(ClapArgs)]
struct Record {
    /// The run id: every channel of the run is named after it.
    #[arg(long)]
    run: String,
    /// The run's suite (see `pd env list`): how prompt states are drawn.
    #[arg(long)]
    suite: Suite,
    /// The task of each environment of the batch, e.g. 2,7,15.
    #[arg(long, value_delimiter = ',', required = true)]
    tasks: Vec<usize>,
    /// The run publishes no denoise frames (its prompts are not a
    /// diffuser's): the Denoising tab says so instead of showing empty views.
    #[arg(long)]
    no_denoising: bool,
    /// The run has no latency samples: the Latency tab says how to get them.
    #[arg(long)]
    no_latency: bool,
    #[command(flatten)]
    output: OutputArgs,
}

/// Where the recording goes: exactly one of these.
#[derive(ClapArgs)]
#[group(skip)]
#[command(group(clap::ArgGroup::new("output").required(true).multiple(false)))]
struct OutputArgs {
    /// Write the recording to this .rrd file (it appears when the recording ends; open it with `rerun FILE`).
    #[arg(long, group = "output")]
    save: Option<PathBuf>,
    /// Open a new native viewer (needs `rerun` on PATH: `pip install rerun-sdk==0.36.3`).
    #[arg(long, group = "output")]
    spawn: bool,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, group = "output")]
    connect: Option<String>,
    /// Serve the web viewer on loopback (starts `rerun --serve-web`, which keeps serving afterwards).
    #[arg(long, group = "output")]
    serve_web: bool,
    /// --serve-web: the gRPC port the data goes to.
    #[arg(long, default_value_t = 9876)]
    grpc_port: u16,
    /// --serve-web: the port of the web page.
    #[arg(long, default_value_t = 9090)]
    web_port: u16,
}

impl OutputArgs {
    fn output(self) -> Output {
        match (self.save, self.spawn, self.connect) {
            (Some(file), ..) => Output::Save(file),
            (_, true, _) => Output::Spawn,
            (_, _, Some(url)) => Output::Connect(url),
            _ => Output::ServeWeb {
                grpc_port: self.grpc_port,
                web_port: self.web_port,
            },
        }
    }
}

pub fn run_process(args: ViewerArgs) -> Result<(), ViewerError> {
    match args.command {
        Command::Inspect { file, json, range } => {
            let recording = Recording::read(&file)?;
            if let Some(timeline) = range {
                match recording.range(&timeline) {
                    Some((first, last)) => println!("{first} {last}"),
                    None => {
                        return Err(ViewerError::NoTimeline {
                            known: recording.timelines().join(", "),
                            path: file,
                            timeline,
                        });
                    }
                }
            } else if json {
                println!(
                    "{}",
                    serde_json::to_string(&recording).expect("a recording serialises")
                );
            } else {
                print!("{}", recording.summary());
            }
            Ok(())
        }
        Command::Curves { name, output } => {
            let opened = output.output().open(&name, None)?;
            let destination = opened.destination();
            let points = crate::curves::record_curves(opened.stream(), std::io::stdin().lock())?;
            opened.close()?;
            pd_protocol::log_line(&format!(
                "pd-viewer: recorded {points} training points to {destination}"
            ));
            Ok(())
        }
        Command::Record(r) => {
            let config = ViewerConfig {
                run: RunId::new(&r.run)?,
                suite: r.suite,
                tasks: r.tasks,
                denoising: !r.no_denoising,
                latency: !r.no_latency,
                output: r.output.output(),
            };
            let report = crate::run(&config)?;
            let c = report.counts;
            pd_protocol::log_line(&format!(
                "pd-viewer: recorded {} rollout frames, {} episode results, {} denoise frames, {} latency samples to {}; lost {} ({} in the channels, {} at the queue)",
                c.rollout,
                c.episodes,
                c.denoise,
                c.latency,
                report.destination,
                c.lost(),
                c.lost_in_channel,
                c.lost_at_queue
            ));
            Ok(())
        }
    }
}
