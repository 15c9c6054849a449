//! PPO's unit tests (GAE, the starting policy, the networks), apart to keep ppo.rs one page.

use super::*;

#[test]
fn gae_with_lambda_one_is_the_discounted_return_minus_value() {
    let rewards = [1.0, 1.0, 1.0];
    let values = [0.5, 0.5, 0.5];
    let (adv, ret) = gae(&rewards, &values, &[0.0, 0.0, 1.0], &[9.0], 0.9, 1.0);
    // The episode ends at the last step: the bootstrap value 9 is ignored.
    let g0 = 1.0 + 0.9 + 0.81;
    assert!((ret[0] as f64 - g0).abs() < 1e-6 && (adv[0] as f64 - (g0 - 0.5)).abs() < 1e-6);
    let (_, ret) = gae(&rewards, &values, &[0.0, 0.0, 0.0], &[9.0], 0.9, 1.0);
    assert!((ret[2] as f64 - (1.0 + 0.9 * 9.0)).abs() < 1e-6);
}

#[test]
fn a_policy_started_at_an_action_predicts_it() {
    let mut agent = Ppo::new(4, 3, PpoConfig::default());
    agent.start_policy_at(&[-0.5, 0.25, 0.8]);
    for obs in [[0.0f32; 4], [0.1, 0.2, 0.3, 0.4]] {
        let a = agent.predict(&[obs.to_vec()]).remove(0);
        for (got, want) in a.iter().zip([-0.5, 0.25, 0.8]) {
            // The head's weights start at gain 0.01: the bias dominates.
            assert!((got - want).abs() < 0.02, "{a:?}");
        }
    }
}

#[test]
fn a_policy_centred_at_an_observation_predicts_the_action_there_and_keeps_its_slope() {
    let mut agent = Ppo::new(4, 2, PpoConfig { log_std_init: -1.0, ..PpoConfig::default() });
    // Weights that make the mean depend on the observation, as training leaves them.
    tch::no_grad(|| {
        let _ = agent.policy.mean.ws.shallow_clone().fill_(0.5);
    });
    let (here, there) = (vec![0.9f32, 0.1, 0.4, 0.7], vec![0.2f32, 0.3, 0.1, 0.0]);
    let before: Vec<f32> = agent.predict(std::slice::from_ref(&there))[0]
        .iter()
        .zip(&agent.predict(std::slice::from_ref(&here))[0])
        .map(|(t, h)| t - h)
        .collect();
    agent.centre_policy_at(&here, &[0.3, -0.6]);
    let at = agent.predict(std::slice::from_ref(&here)).remove(0);
    assert!((at[0] - 0.3).abs() < 1e-5 && (at[1] + 0.6).abs() < 1e-5, "{at:?}");
    let after: Vec<f32> = agent.predict(&[there])[0].iter().zip(&at).map(|(t, h)| t - h).collect();
    for (b, a) in before.iter().zip(&after) {
        assert!((b - a).abs() < 1e-5, "the dependence on the observation changed: {before:?} → {after:?}");
    }
    agent.set_std(0.1);
    let std = agent.policy.log_std.exp();
    assert!((std.double_value(&[1]) - 0.1).abs() < 1e-6);
}

#[test]
fn sb3_s_two_networks_by_default_and_old_checkpoints_read_as_shared() {
    let names = |cfg: PpoConfig| {
        let agent = Ppo::new(3, 2, cfg);
        let mut v: Vec<String> = agent.vs.variables().into_keys().collect();
        v.sort();
        v
    };
    let separate = names(PpoConfig::default());
    assert!(separate.iter().any(|n| n.starts_with("pi0")) && separate.iter().any(|n| n.starts_with("vf1")));
    assert!(!separate.iter().any(|n| n.starts_with("trunk")), "{separate:?}");
    let shared = names(PpoConfig { shared_trunk: true, ..Default::default() });
    assert!(shared.iter().any(|n| n.starts_with("trunk0")) && !shared.iter().any(|n| n.starts_with("vf")));
    let old: PpoConfig = serde_json::from_str(r#"{"net_arch": [64, 64]}"#).unwrap();
    assert!(old.shared_trunk, "an agent.json from before the option had a shared trunk");
}

/// Demonstrations over points whose features are `render(x)`: every train
/// point towards every other, and every train point towards each held-out one.
fn demonstrations(
    train: Vec<Vec<f32>>,
    held_out: Vec<Vec<f32>>,
    render: impl Fn(&[f32]) -> Vec<f32>,
) -> crate::DemonstrationSplit {
    use crate::{DemonstrationPoint, DemonstrationSplit, Pair};
    let n = train.len() as u32;
    let pairs = |to: std::ops::Range<u32>, same: bool| -> Vec<Pair> {
        to.flat_map(|to| (0..n).filter(move |&from| !same || from != to).map(move |from| Pair { from, to }))
            .collect()
    };
    let total = n + held_out.len() as u32;
    DemonstrationSplit {
        points: train
            .into_iter()
            .chain(held_out)
            .map(|x| DemonstrationPoint { features: render(&x), x })
            .collect(),
        step_size: 1.0,
        train: pairs(0..n, true),
        held_out: pairs(n..total, false),
    }
}

#[test]
fn behaviour_cloning_fits_the_policy_s_mean_and_leaves_the_value_alone() {
    // A smooth "render" of 2 parameters into 4 features; the action is the
    // move to the target's parameters (one step is 1, so never clipped here).
    let render = |x: &[f32]| vec![x[0].tanh(), x[1], x[0] * x[1], (x[0] - x[1]).sin()];
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut points = |n: usize| -> Vec<Vec<f32>> {
        (0..n).map(|_| (0..2).map(|_| rng.random_range(-0.45..0.45)).collect()).collect()
    };
    let split = demonstrations(points(48), points(8), render);
    let mut agent = Ppo::new(6, 2, PpoConfig::default());
    let held_out_obs: Vec<Vec<f32>> = split.held_out.iter().map(|&p| split.observation(p)).collect();
    let value = |agent: &Ppo| tch::no_grad(|| agent.policy.forward(&agent.normalized(&held_out_obs)).1);
    let value_before = value(&agent);
    let stats = agent.clone_behaviour(&split, CloneOptions { epochs: 60, ..Default::default() }).unwrap();
    assert_eq!((stats.demonstrations, stats.held_out_demonstrations), (48 * 47, 8 * 48));
    assert!(stats.loss < 0.1 * stats.loss_before, "{stats:?}");
    assert!(stats.held_out_loss.unwrap() < 0.1 * stats.held_out_loss_before.unwrap(), "{stats:?}");
    // predict() gives the fitted map: from (0.3, -0.2) towards (-0.1, 0.1).
    let (from, to) = ([0.3f32, -0.2], [-0.1f32, 0.1]);
    let (f, t) = (render(&from), render(&to));
    let obs: Vec<f32> = f.iter().zip(&t).map(|(f, t)| f - t).chain(from).collect();
    let a = agent.predict(&[obs]).remove(0);
    assert!((a[0] + 0.4).abs() < 0.1 && (a[1] - 0.3).abs() < 0.1, "{a:?}");
    // The value network is PPO's to learn: unchanged by the fit.
    assert!(f64::try_from((value(&agent) - value_before).abs().max()).unwrap() < 1e-9);
}

#[test]
fn behaviour_cloning_sets_the_std_to_the_residual_spread_of_each_action() {
    // Parameter 0 shows in the render, parameter 1 not at all: the move in
    // it is the target's value, which nothing observed predicts (uniform in
    // ±0.3·√3, std 0.3), while the move in parameter 0 is read off exactly.
    let spread = 0.3 * 3f32.sqrt();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let train: Vec<Vec<f32>> =
        (0..96).map(|_| vec![rng.random_range(-0.5..0.5), rng.random_range(-spread..spread)]).collect();
    // Held-out targets spread evenly over parameter 1, so that their spread is the range's.
    let held_out: Vec<Vec<f32>> = (0..64)
        .map(|k| vec![rng.random_range(-0.5..0.5), spread * ((k as f32 + 0.5) / 32.0 - 1.0)])
        .collect();
    let split = demonstrations(train, held_out, |x| vec![x[0]]);
    let mut agent = Ppo::new(3, 2, PpoConfig::default());
    let stats = agent.clone_behaviour(&split, CloneOptions { epochs: 10, ..Default::default() }).unwrap();
    let std = Vec::<f32>::try_from(agent.policy.log_std.exp()).unwrap();
    assert!(std[0] < 0.1, "a predictable action keeps little spread: {std:?}");
    assert!((std[1] - 0.3).abs() < 0.05, "the unpredictable one gets its noise's: {std:?}");
    assert!((stats.std.unwrap() - f64::from(std[0] + std[1]) / 2.0).abs() < 1e-6, "{stats:?}");
}
