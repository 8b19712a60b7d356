use burn::tensor::Device;
use maniflow::rollout::{Env, ObsHistory};
use maniflow::train::checkpoint;
use maniflow_sim::{ObsOptions, PushTask, SimEnv};

fn main() {
    let device = Device::flex();
    let policy = checkpoint::load_policy(
        std::path::Path::new(&std::env::args().nth(1).unwrap()),
        &device,
    )
    .unwrap();
    let seed: u64 = std::env::args()
        .nth(2)
        .map(|s| s.parse().unwrap())
        .unwrap_or(100000);
    let mut env = PushTask::new(ObsOptions::default());
    let mut expert_env = PushTask::new(ObsOptions::default());
    let mut h = ObsHistory::new(2);
    h.reset(env.reset(seed));
    expert_env.reset(seed);
    let mut queue: Vec<Vec<f32>> = vec![];
    for t in 0..80 {
        if queue.is_empty() {
            let pred = policy
                .predict(&h.to_observation(3), None, 1, t as u64, &device)
                .unwrap();
            queue = pred
                .action
                .data
                .chunks(2)
                .map(|c| c.to_vec())
                .rev()
                .collect();
        }
        let a = queue.pop().unwrap();
        let ex = expert_env_action(&mut env);
        let pc = h.to_observation(3).point_cloud.data;
        let high = pc.chunks(3).filter(|p| p[2] > 0.03).count();
        println!(
            "t={t} ee={:?} puck={:?} act={:?} expert={:?} pts>3cm={high}",
            env.ee_xy(),
            env.puck_xy(),
            a,
            ex
        );
        let s = env.step(&a);
        h.push(s.obs);
        if s.success {
            println!("success");
            break;
        }
    }
    let _ = expert_env;
}

fn expert_env_action(env: &mut PushTask) -> Vec<f32> {
    env.expert_action()
}
