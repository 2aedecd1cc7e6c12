//! The closed loop env → policy → env, measured three ways on identical
//! work (cheetah-vel, B environments, the random policy, dataset prompts):
//!
//! 1. **iceoryx2**: the real pd-env, pd-policy and pd-prompt processes
//!    (`pd_launch::launch`), zero-copy shared memory, with each of [`WAITS`]
//!    (the last with env and policy pinned to one CPU);
//! 2. **crossbeam**: the same library code on two threads of one process,
//!    boxed messages over crossbeam channels;
//! 3. **unix socket**: two processes (this bench runs itself as the policy
//!    side), every message serialised into a byte buffer and sent over a
//!    Unix domain socket with blocking reads.
//!
//! Per step, the env side measures the round trip (observations sent →
//! actions received: two transports and the policy's compute) and its own
//! step. It prints the medians and the ratios of the round trips within the
//! same run. Run it with
//! `cargo bench -p pd --bench closed_loop -- [--batches 1,8,32] [--steps 2000] [--repeats 3]`
//! after `cargo build --release --workspace --bins`.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use pd_env::EnvBatch;
use pd_harness::LocalPolicy;
use pd_launch::LaunchPlan;
use pd_protocol::{ActionBatch, Hop, Message, ObservationBatch, WaitStrategy};

const HORIZON: usize = 200;

/// The iceoryx2 runs' hot-path wait strategies, and whether env and policy
/// share one CPU: the default (a 50 µs spin), a spin that outlasts a
/// 32-environment env step (so the policy is still spinning when the
/// observations come), blocking only, and `yield` on one CPU (each side
/// hands the core to the other while it waits).
const WAITS: [(WaitStrategy, bool); 4] = [
    (WaitStrategy::HOT_PATH, false),
    (
        WaitStrategy::SpinThenBlock {
            spin: std::time::Duration::from_millis(3),
        },
        false,
    ),
    (WaitStrategy::Block, false),
    (WaitStrategy::Yield, true),
];

/// "`wait`", or "`wait`, one CPU".
fn wait_label(wait: WaitStrategy, one_cpu: bool) -> String {
    if one_cpu {
        format!("{wait}, one CPU")
    } else {
        wait.to_string()
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    if let Some(socket) = value("--uds-policy") {
        let file = PathBuf::from(value("--plan").expect("--plan with --uds-policy"));
        uds_policy(
            &PathBuf::from(socket),
            &LaunchPlan::load(&file).expect("the bench's launch file"),
        );
        return;
    }
    let batches: Vec<usize> = value("--batches")
        .unwrap_or_else(|| "1,8,32".into())
        .split(',')
        .map(|b| b.parse().expect("--batches: numbers"))
        .collect();
    let steps: usize = value("--steps").map_or(2000, |s| s.parse().expect("--steps: a number"));
    let repeats: usize = value("--repeats").map_or(3, |s| s.parse().expect("--repeats: a number"));
    let dir = std::env::temp_dir().join(format!("pd-closed-loop-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    println!(
        "closed loop env → policy → env, cheetah-vel, random policy, {steps} steps per measurement, median of {repeats} repeats"
    );
    println!(
        "medians in µs; round trip = observations sent → actions received (2 transports + policy compute)"
    );
    println!(
        "{:>4}  {:<38} {:>12} {:>10}  {:>22}",
        "B", "transport", "round trip", "env step", "round trip / first row"
    );
    for &envs in &batches {
        let file = launch_file(&dir, envs, steps);
        let plan = LaunchPlan::load(&file).expect("the bench's launch file");
        // Each transport once per repeat, in turn, so a change of the
        // machine's load lands on all of them; then the median over repeats.
        let mut runs: Vec<(String, Vec<f64>, Vec<f64>)> = Vec::new();
        for repeat in 0..repeats {
            let mut measured = Vec::new();
            for (index, &(wait, one_cpu)) in WAITS.iter().enumerate() {
                let mut run = plan.profiled(repeat * WAITS.len() + index, wait);
                if one_cpu {
                    // The last CPU: the first is where the kernel tends to take its interrupts.
                    let cpu = std::thread::available_parallelism().map_or(0, |n| n.get() - 1);
                    run.processes
                        .iter_mut()
                        .filter(|p| p.name == "env" || p.name == "policy")
                        .for_each(|p| p.cpus = vec![cpu]);
                }
                measured.push((
                    format!("iceoryx2 processes, {}", wait_label(wait, one_cpu)),
                    iceoryx2(&run),
                ));
            }
            measured.push(("crossbeam, one process".into(), crossbeam(&plan)));
            measured.push((
                "unix socket processes, serialised".into(),
                unix_socket(&file, &plan),
            ));
            if runs.is_empty() {
                runs = measured
                    .iter()
                    .map(|(name, _)| (name.clone(), Vec::new(), Vec::new()))
                    .collect();
            }
            for ((_, rts, steps), (_, (rt, step))) in runs.iter_mut().zip(measured) {
                rts.push(rt);
                steps.push(step);
            }
        }
        let rows: Vec<(String, f64, f64)> = runs
            .into_iter()
            .map(|(name, mut rts, mut steps)| (name, median(&mut rts), median(&mut steps)))
            .collect();
        let ours = rows[0].1;
        for (name, rt, step) in &rows {
            println!(
                "{envs:>4}  {name:<38} {rt:>12.1} {step:>10.1}  {:>22.2}",
                rt / ours
            );
        }
        let (crossbeam_rt, socket_rt) = (rows[WAITS.len()].1, rows[WAITS.len() + 1].1);
        for (&(wait, one_cpu), (_, rt, _)) in WAITS.iter().zip(&rows) {
            println!(
                "{envs:>4}  iceoryx2 with {}: unix socket / iceoryx2 = {:.2}×, crossbeam / iceoryx2 = {:.2}×",
                wait_label(wait, one_cpu),
                socket_rt / rt,
                crossbeam_rt / rt
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn launch_file(dir: &Path, envs: usize, steps: usize) -> PathBuf {
    let tasks: Vec<usize> = (0..envs).map(|i| [2, 7, 15, 23, 26][i % 5]).collect();
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/fewshot");
    let text = format!(
        "suite = \"cheetah-vel\"\ntasks = {tasks:?}\nepisodes = {}\n[policy]\nbackend = \"random\"\n[prompt]\ndata = \"{}\"\n",
        steps.div_ceil(HORIZON),
        data.display()
    );
    let path = dir.join(format!("closed-loop-{envs}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn micros(samples: Option<&Vec<u64>>) -> f64 {
    let mut values: Vec<f64> = samples
        .expect("latency samples of the hop")
        .iter()
        .map(|&ns| ns as f64 / 1000.0)
        .collect();
    median(&mut values)
}

/// The real processes; the medians of their latency samples.
fn iceoryx2(plan: &LaunchPlan) -> (f64, f64) {
    let report =
        pd_launch::launch(plan, &mut |line| eprintln!("{line}")).expect("launching the processes");
    assert_eq!(
        report.outcome,
        pd_launch::Outcome::Completed,
        "the iceoryx2 run did not complete"
    );
    (
        micros(report.latency.get(&(Hop::StepRoundTrip as u8))),
        micros(report.latency.get(&(Hop::EnvStep as u8))),
    )
}

/// The round trips and env steps measured by the env side, as medians in µs.
#[derive(Default)]
struct Timings {
    round_trips: Vec<f64>,
    env_steps: Vec<f64>,
}

impl Timings {
    fn medians(mut self) -> (f64, f64) {
        (median(&mut self.round_trips), median(&mut self.env_steps))
    }
}

/// Runs the env side of the loop; `round_trip` sends the observations and
/// returns the answering actions.
fn env_loop(
    plan: &LaunchPlan,
    mut round_trip: impl FnMut(&ObservationBatch) -> Box<ActionBatch>,
) -> (f64, f64) {
    let mut env = EnvBatch::new(plan.env_config(Vec::new())).expect("the bench's environments");
    let mut observations = Box::new(ObservationBatch::zeroed());
    let mut finished = Vec::new();
    let mut timings = Timings::default();
    while !env.is_finished() {
        env.write_observations(&mut observations).unwrap();
        let sent = Instant::now();
        let actions = round_trip(&observations);
        let received = Instant::now();
        env.step(actions.actions(), actions.act_dim(), &mut finished)
            .unwrap();
        timings
            .round_trips
            .push((received - sent).as_secs_f64() * 1e6);
        timings
            .env_steps
            .push(received.elapsed().as_secs_f64() * 1e6);
    }
    timings.medians()
}

/// The plan's policy and prompt services, called directly.
fn local_policy(plan: &LaunchPlan) -> LocalPolicy {
    LocalPolicy::new(plan.suite, plan.tasks.clone(), &plan.policy, &plan.prompt).unwrap()
}

/// The policy's answer as an action batch.
fn answer(policy: &mut LocalPolicy, observations: &ObservationBatch) -> Box<ActionBatch> {
    let act_dim = policy.act_dim();
    let mut actions = Box::new(ActionBatch::zeroed());
    actions
        .write(
            observations.step(),
            act_dim,
            policy.answer(observations).unwrap(),
        )
        .unwrap();
    actions
}

/// Env and policy on two threads of this process, boxed messages over crossbeam channels.
fn crossbeam(plan: &LaunchPlan) -> (f64, f64) {
    let (obs_tx, obs_rx) = crossbeam::channel::bounded::<Box<ObservationBatch>>(1);
    let (act_tx, act_rx) = crossbeam::channel::bounded::<Box<ActionBatch>>(1);
    let policy_plan = plan.clone();
    let policy = std::thread::spawn(move || {
        let mut policy = local_policy(&policy_plan);
        for observations in obs_rx {
            act_tx.send(answer(&mut policy, &observations)).unwrap();
        }
    });
    let medians = env_loop(plan, |observations| {
        obs_tx.send(Box::new(*observations)).unwrap();
        act_rx.recv().unwrap()
    });
    drop(obs_tx);
    policy.join().unwrap();
    medians
}

/// Writes one length-prefixed frame.
fn send_frame(stream: &mut UnixStream, bytes: &[u8]) {
    stream
        .write_all(&(bytes.len() as u32).to_le_bytes())
        .unwrap();
    stream.write_all(bytes).unwrap();
}

/// Reads one length-prefixed frame into `bytes`; false at the end of the stream.
fn receive_frame(stream: &mut UnixStream, bytes: &mut Vec<u8>) -> bool {
    let mut len = [0u8; 4];
    if stream.read_exact(&mut len).is_err() {
        return false;
    }
    bytes.resize(u32::from_le_bytes(len) as usize, 0);
    stream.read_exact(bytes).unwrap();
    true
}

/// The observation batch's used fields, little-endian.
fn encode_observations(o: &ObservationBatch, out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&o.step().to_le_bytes());
    out.extend_from_slice(&(o.num_envs() as u32).to_le_bytes());
    out.extend_from_slice(&(o.obs_dim() as u32).to_le_bytes());
    for i in 0..o.num_envs() {
        out.extend_from_slice(&o.episode(i).unwrap().to_le_bytes());
        out.push(o.episode_start(i).unwrap() as u8);
        out.push(o.done(i).unwrap() as u8);
        out.extend_from_slice(&o.reward(i).unwrap().to_le_bytes());
    }
    o.observations()
        .iter()
        .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
}

fn decode_observations(bytes: &[u8], o: &mut ObservationBatch) {
    let u32_at = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
    let step = u64::from_le_bytes(bytes[..8].try_into().unwrap());
    let (envs, obs_dim) = (u32_at(8) as usize, u32_at(12) as usize);
    let values = 16 + envs * 10;
    let observations: Vec<f32> = bytes[values..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    o.write(step, obs_dim, &observations).unwrap();
    for i in 0..envs {
        let at = 16 + i * 10;
        o.set_episode(i, u32_at(at), bytes[at + 4] != 0, bytes[at + 5] != 0)
            .unwrap();
        o.set_reward(
            i,
            f32::from_le_bytes(bytes[at + 6..at + 10].try_into().unwrap()),
        )
        .unwrap();
    }
}

fn encode_actions(a: &ActionBatch, out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&a.step().to_le_bytes());
    out.extend_from_slice(&(a.act_dim() as u32).to_le_bytes());
    a.actions()
        .iter()
        .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
}

fn decode_actions(bytes: &[u8], a: &mut ActionBatch) {
    let step = u64::from_le_bytes(bytes[..8].try_into().unwrap());
    let act_dim = u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize;
    let actions: Vec<f32> = bytes[12..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    a.write(step, act_dim, &actions).unwrap();
}

/// Env here, the policy in a second process (this bench with --uds-policy),
/// serialised messages over a Unix domain socket.
fn unix_socket(file: &Path, plan: &LaunchPlan) -> (f64, f64) {
    let socket = file.with_extension("sock");
    let _ = std::fs::remove_file(&socket);
    let listener = UnixListener::bind(&socket).unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--uds-policy",
            socket.to_str().unwrap(),
            "--plan",
            file.to_str().unwrap(),
        ])
        .spawn()
        .unwrap();
    let (mut stream, _) = listener.accept().unwrap();
    let mut bytes = Vec::new();
    let medians = env_loop(plan, |observations| {
        encode_observations(observations, &mut bytes);
        send_frame(&mut stream, &bytes);
        assert!(
            receive_frame(&mut stream, &mut bytes),
            "the socket policy hung up"
        );
        let mut actions = Box::new(ActionBatch::zeroed());
        decode_actions(&bytes, &mut actions);
        actions
    });
    drop(stream);
    child.wait().unwrap();
    let _ = std::fs::remove_file(&socket);
    medians
}

/// The policy side of [`unix_socket`].
fn uds_policy(socket: &Path, plan: &LaunchPlan) {
    let mut stream = UnixStream::connect(socket).unwrap();
    let mut policy = local_policy(plan);
    let mut observations = Box::new(ObservationBatch::zeroed());
    let mut bytes = Vec::new();
    while receive_frame(&mut stream, &mut bytes) {
        decode_observations(&bytes, &mut observations);
        encode_actions(&answer(&mut policy, &observations), &mut bytes);
        send_frame(&mut stream, &bytes);
    }
}
