use pd_sim::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let suite: Suite = args[1].parse().unwrap();
    let task: usize = args[2].parse().unwrap();
    let samples: usize = args[3].parse().unwrap();
    let horizon: usize = args[4].parse().unwrap();
    let mut env = Env::new(suite, task).unwrap();
    let cfg = MppiConfig { samples, horizon, ..mppi_config(suite) };
    let mut mppi = MppiExpert::new(&env, cfg, 1).unwrap();
    env.reset(1);
    let mut ret = 0.0;
    loop {
        let a = mppi.act(&env);
        let s = env.step(&a).unwrap();
        ret += s.reward;
        if s.truncated { break; }
    }
    println!("{suite} task {task} samples {samples} horizon {horizon}: return {ret:.1}");
}
