//! PPO is a correct PPO: it learns fast pure-Rust tasks, and checkpoints
//! restore it exactly.
#![cfg(feature = "rl")] // PPO: the full build only

use tgv_twin::rl::classic::{Pendulum, TargetMatch};
use tgv_twin::rl::{check_env, Ppo, PpoConfig, SyncVecEnv, UpdateStats, VecEnv};

fn target_env(n: usize) -> SyncVecEnv<TargetMatch> {
    SyncVecEnv { envs: (0..n).map(|_| TargetMatch::new(vec![0.5, -0.3, 0.8], 8)).collect() }
}

fn small_config(seed: u64) -> PpoConfig {
    PpoConfig { n_steps: 128, batch_size: 64, learning_rate: 1e-3, seed, ..Default::default() }
}

#[test]
fn ppo_converges_on_target_matching_within_a_small_budget() {
    let mut env = target_env(4);
    check_env(&mut env, 10, 1).unwrap();
    let mut agent = Ppo::new(3, 3, small_config(7));
    let mut history: Vec<UpdateStats> = Vec::new();
    agent
        .learn(&mut env, 40_000, &mut |_, s, _| {
            history.push(s.clone());
            Ok(true)
        })
        .unwrap();
    let first = history[0].info_means["distance"];
    let last = history.last().unwrap().info_means["distance"];
    println!("distance {first:.3} → {last:.3}, std {:.3}", history.last().unwrap().std);
    assert!(last < 0.25 && last < 0.3 * first, "distance {first} → {last}");
    // The environment sees the action clipped to its box; so must the check (the
    // target's 0.8 lies near the edge, where a mean past 1 costs little).
    let a = agent.predict(&[vec![0.0; 3]]);
    let err: f32 =
        a[0].iter().zip([0.5, -0.3, 0.8]).map(|(x, t)| (x.clamp(-1.0, 1.0) - t).powi(2)).sum::<f32>().sqrt();
    assert!(err < 0.25, "deterministic action {a:?}, {err} from the target (a random one is ~0.9)");
    for s in &history {
        assert!(s.approx_kl.is_finite() && s.clip_fraction >= 0.0 && s.clip_fraction <= 1.0);
    }
}

#[test]
fn checkpoint_round_trip_same_actions_same_next_update_and_step_count() {
    let mut env = target_env(2);
    let mut agent = Ppo::new(3, 3, PpoConfig { normalize_observations: true, ..small_config(3) });
    agent.learn(&mut env, 512, &mut |_, _, _| Ok(true)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    agent.save(dir.path()).unwrap();
    let mut restored = Ppo::load(dir.path()).unwrap();
    assert_eq!(restored.total_steps, agent.total_steps);
    assert_eq!(restored.updates, agent.updates);
    let probes = vec![vec![0.1, -0.2, 0.3], vec![0.9, 0.0, -0.5]];
    assert_eq!(agent.predict(&probes), restored.predict(&probes));

    // The same rollout data gives the same update in both.
    let n = 64;
    let rollout = || tgv_twin::rl::ppo::Rollout {
        obs: (0..n * 3).map(|i| ((i * 37 % 17) as f32) / 17.0 - 0.5).collect(),
        actions: (0..n * 3).map(|i| ((i * 11 % 13) as f32) / 13.0 - 0.5).collect(),
        log_probs: vec![-2.0; n],
        values: vec![0.1; n],
        rewards: vec![-0.5; n],
        dones: vec![0.0; n],
        advantages: (0..n).map(|i| (i as f32 - 32.0) / 32.0).collect(),
        returns: vec![-0.4; n],
    };
    let a = agent.update(&rollout());
    let b = restored.update(&rollout());
    assert_eq!(a.policy_loss, b.policy_loss);
    assert_eq!(a.value_loss, b.value_loss);
    assert_eq!(agent.predict(&probes), restored.predict(&probes));

    // Resuming continues the step counter.
    let before = restored.total_steps;
    restored.learn(&mut env, 256, &mut |_, _, _| Ok(true)).unwrap();
    assert_eq!(restored.total_steps, before + 256);
}

#[test]
fn env_checker_catches_a_nondeterministic_env() {
    struct Flaky(u32);
    impl VecEnv for Flaky {
        fn num_envs(&self) -> usize {
            1
        }
        fn observation_space(&self) -> tgv_twin::rl::BoxSpace {
            tgv_twin::rl::BoxSpace::uniform(1, 0.0, 10.0)
        }
        fn action_space(&self) -> tgv_twin::rl::BoxSpace {
            tgv_twin::rl::BoxSpace::uniform(1, -1.0, 1.0)
        }
        fn reset(&mut self, _: Option<u64>) -> Result<Vec<Vec<f32>>, tgv_twin::rl::RlError> {
            self.0 += 1;
            Ok(vec![vec![self.0 as f32]])
        }
        fn step(&mut self, _: &[Vec<f32>]) -> Result<Vec<tgv_twin::rl::VecStep>, tgv_twin::rl::RlError> {
            Ok(vec![tgv_twin::rl::VecStep {
                obs: vec![1.0],
                reward: 0.0,
                terminated: false,
                truncated: false,
                final_obs: None,
                info: Default::default(),
            }])
        }
    }
    assert!(check_env(&mut Flaky(0), 3, 0).unwrap_err().contains("different"));
}

/// Pendulum-v1 to a mean return ≥ −250 within 300,000 steps. About 10 minutes
/// on 2 cores: `cargo test --release --test ppo -- --ignored pendulum --nocapture`.
#[test]
#[ignore]
fn pendulum_reaches_minus_250() {
    let mut env = SyncVecEnv { envs: (0..4).map(Pendulum::new).collect() };
    let cfg = PpoConfig {
        n_steps: 1024,
        batch_size: 64,
        n_epochs: 10,
        gamma: 0.9,
        gae_lambda: 0.95,
        learning_rate: 1e-3,
        clip_range: 0.2,
        ent_coef: 0.0,
        log_std_init: -0.5,
        normalize_observations: false,
        seed: 0,
        ..Default::default()
    };
    let mut agent = Ppo::new(3, 1, cfg);
    let mut best = f64::NEG_INFINITY;
    agent
        .learn(&mut env, 300_000, &mut |_, s, _| {
            if s.mean_episode_reward.is_finite() {
                best = best.max(s.mean_episode_reward);
            }
            println!("steps {:>7} mean episode reward {:>9.1}", s.total_steps, s.mean_episode_reward);
            Ok(s.mean_episode_reward < -150.0 || !s.mean_episode_reward.is_finite())
        })
        .unwrap();
    assert!(best >= -250.0, "best mean return {best}");
}
