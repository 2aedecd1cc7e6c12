use pd_sim::*;
use std::time::Instant;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let suite: Suite = args[1].parse().unwrap();
    let task: usize = args[2].parse().unwrap();
    let quality: Quality = args[3].parse().unwrap();
    let mut env = Env::new(suite, task).unwrap();
    let mut policy = BehaviourPolicy::new(&env, quality, 1).unwrap();
    let mut obs = env.reset(1);
    let t = Instant::now();
    let mut ret = 0.0;
    loop {
        let a = policy.act(&env, &obs);
        let s = env.step(&a).unwrap();
        obs = s.obs;
        ret += s.reward;
        if s.truncated || s.terminated { break; }
    }
    println!("{suite} task {task} {quality}: return {ret:.1}, {:.1}s", t.elapsed().as_secs_f64());
}
