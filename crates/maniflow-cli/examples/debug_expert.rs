use maniflow::rollout::Env;
use maniflow_sim::{ObsOptions, PushTask, SimEnv};
fn main() {
    let mut env = PushTask::new(ObsOptions::default());
    env.reset(1000);
    for t in 0..30 {
        let a = env.expert_action();
        let s = env.step(&a);
        println!("t={t} ee={:?} puck={:?} a={:?} succ={}", env.ee_xy(), env.puck_xy(), a, s.success);
    }
}
