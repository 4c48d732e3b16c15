//! The learner's math against independent references: finite differences, hand-computed
//! advantages and Adam, the closed-form Gaussian KL.

use learner::adam::Adam;
use learner::advantage::{bootstrap, classic, gae};
use learner::ppo::{LossSettings, Minibatch, Scratch, approx_kl, loss_and_grad};
use nalgebra::DMatrix;
use policy::gaussian;
use policy::layout::PolicyLayout;
use policy::mlp::Activation;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

/// log π(a|s) of each column under `params`, by the policy crate's forward pass and Gaussian.
fn log_probs_under(
    layout: &PolicyLayout,
    params: &[f32],
    obs: &DMatrix<f32>,
    actions: &DMatrix<f32>,
) -> Vec<f32> {
    let n = obs.ncols();
    let mut cache = policy::mlp::ForwardCache::new(layout.obs_dim, n);
    cache.input_mut(n).copy_from(obs);
    layout
        .policy_shape()
        .forward(&params[layout.policy_range()], &mut cache);
    (0..n)
        .map(|i| {
            gaussian::log_prob(
                cache.output().column(i).as_slice(),
                &params[layout.log_std_range()],
                actions.column(i).as_slice(),
            )
        })
        .collect()
}

fn minibatch(
    layout: &PolicyLayout,
    params: &[f32],
    batch: usize,
    ratio_shift: f32,
    rng: &mut Pcg64,
) -> Minibatch {
    let mut normal = |n: usize, scale: f32| -> Vec<f32> {
        (0..n)
            .map(|_| scale * rng.sample::<f32, _>(StandardNormal))
            .collect()
    };
    let obs = DMatrix::from_vec(layout.obs_dim, batch, normal(layout.obs_dim * batch, 1.0));
    let actions = DMatrix::from_vec(layout.act_dim, batch, normal(layout.act_dim * batch, 1.0));
    // Old log-probs: the current policy's, shifted so some ratios sit outside the clip range.
    let shifts = normal(batch, ratio_shift);
    let old_log_probs: Vec<f32> = log_probs_under(layout, params, &obs, &actions)
        .iter()
        .zip(&shifts)
        .map(|(lp, shift)| lp + shift)
        .collect();
    // Weights as the decoupled objective's π_old / π_behaviour: around 1, some far from it.
    let weights = normal(batch, 0.5).iter().map(|x| x.exp()).collect();
    Minibatch {
        obs,
        actions,
        old_log_probs,
        weights,
        advantages: normal(batch, 2.0),
        returns: normal(batch, 3.0),
        // Around V's outputs at these parameters (small): some samples inside the value clip
        // range, some outside.
        old_values: normal(batch, 0.4),
    }
}

/// Central differences of the total loss against the analytic gradient, on parameters drawn
/// from every group (policy hidden and head layers, log_std, value hidden and head layers).
fn check_gradient(
    activation: Activation,
    ratio_shift: f32,
    ent_coeff: f64,
    vf_coef: f64,
    vf_clip: Option<f64>,
) {
    let layout = PolicyLayout::new(6, 2, activation);
    let mut rng = Pcg64::seed_from_u64(42);
    let mut params = layout.init(0.7, &mut rng);
    for p in params.iter_mut() {
        *p += 0.05 * rng.sample::<f32, _>(StandardNormal); // break the zero biases and tiny head
    }
    let mb = minibatch(&layout, &params, 32, ratio_shift, &mut rng);
    let mut scratch = Scratch::new(&layout);
    let mut grad = vec![0.0f32; params.len()];
    loss_and_grad(
        &layout,
        &params,
        &mb,
        LossSettings {
            clip: 0.2,
            ent_coeff,
            learn_std: true,
            vf_coef,
            vf_clip,
        },
        &mut scratch,
        Some(&mut grad),
    );

    let p_layers = layout.policy_shape().layers();
    let v_layers = layout.value_shape().layers();
    let v0 = layout.value_range().start;
    let mut picks: Vec<usize> = Vec::new();
    for l in &p_layers {
        picks.extend((0..6).map(|k| l.weight + (k * 37) % (l.inputs * l.outputs)));
        picks.push(l.bias + 1 % l.outputs);
    }
    picks.extend(layout.log_std_range());
    for l in &v_layers {
        picks.extend((0..6).map(|k| v0 + l.weight + (k * 41) % (l.inputs * l.outputs)));
        picks.push(v0 + l.bias);
    }
    // Small steps where the loss has kinks (ReLU, the clip's corners), so few straddle one.
    let smooth = activation == Activation::Tanh && ratio_shift == 0.0;
    let h = if smooth { 1e-2f32 } else { 2e-3 };
    let mut bad = Vec::new();
    let settings = LossSettings {
        clip: 0.2,
        ent_coeff,
        learn_std: true,
        vf_coef,
        vf_clip,
    };
    let mut loss_with = |i: usize, delta: f32| {
        let mut p = params.clone();
        p[i] += delta;
        loss_and_grad(&layout, &p, &mb, settings, &mut scratch, None).total
    };
    // Relative, with a floor at the f32 rounding noise of a central difference of this loss (a
    // few ulps of the loss over 2h), far below the gradients checked: a zero or wrong gradient
    // does not pass.
    let loss0 = loss_with(0, 0.0).abs().max(1.0);
    let noise = 8.0 * f32::EPSILON as f64 * loss0 / h as f64;
    let mut measured = 0;
    for &i in &picks {
        let (lp, lm) = (loss_with(i, h), loss_with(i, -h));
        let fd = (lp - lm) / (2.0 * h as f64);
        let an = grad[i] as f64;
        if (fd - an).abs() > noise + 3e-2 * an.abs().max(fd.abs()) {
            bad.push((i, an, fd));
        }
        if fd.abs() > 10.0 * noise {
            measured += 1;
        }
    }
    // The check means something only where the gradient stands well above the noise floor: in
    // the smooth case (h = 1e-2) three in four picks must (the kinked cases need a small h, so
    // their floor is higher).
    assert!(
        !smooth || measured * 4 >= picks.len() * 3,
        "{activation:?}: only {measured} of {} picks have a gradient above 10x the noise {noise:e}",
        picks.len()
    );
    // ReLU kinks and the clip's corners may sit inside ±h for an odd parameter; nothing more.
    let allowed = if smooth { 0 } else { picks.len() / 20 };
    assert!(
        bad.len() <= allowed,
        "{activation:?} shift {ratio_shift}: {} of {} differ: {bad:?}",
        bad.len(),
        picks.len()
    );
    assert!(grad.iter().any(|&g| g != 0.0));
}

#[test]
fn gradient_of_the_whole_loss_matches_finite_differences_tanh() {
    check_gradient(Activation::Tanh, 0.0, 0.0, 1.0, None);
}

#[test]
fn gradient_with_clipped_ratios_and_entropy_matches_finite_differences() {
    check_gradient(Activation::Tanh, 0.5, 0.01, 1.0, None);
}

#[test]
fn gradient_of_the_whole_loss_matches_finite_differences_relu() {
    check_gradient(Activation::Relu, 0.0, 0.0, 1.0, None);
}

#[test]
fn gradient_with_value_clipping_and_a_value_coefficient_matches_finite_differences() {
    check_gradient(Activation::Tanh, 0.0, 0.0, 0.5, Some(0.2));
    check_gradient(Activation::Tanh, 0.5, 0.01, 2.0, Some(0.05));
}

#[test]
fn clipped_ratios_carry_no_policy_gradient() {
    // All ratios far above 1 + clip with positive advantages: the surrogate is flat.
    let layout = PolicyLayout::new(4, 1, Activation::Tanh);
    let mut rng = Pcg64::seed_from_u64(5);
    let params = layout.init(1.0, &mut rng);
    let mut mb = minibatch(&layout, &params, 16, 0.0, &mut rng);
    mb.old_log_probs.iter_mut().for_each(|l| *l -= 3.0); // ratio e³ ≈ 20
    mb.advantages.iter_mut().for_each(|a| *a = a.abs() + 0.1);
    let mut grad = vec![0.0; params.len()];
    loss_and_grad(
        &layout,
        &params,
        &mb,
        LossSettings {
            clip: 0.2,
            ent_coeff: 0.0,
            learn_std: true,
            vf_coef: 1.0,
            vf_clip: None,
        },
        &mut Scratch::new(&layout),
        Some(&mut grad),
    );
    assert!(grad[layout.policy_range()].iter().all(|&g| g == 0.0));
    assert!(grad[layout.log_std_range()].iter().all(|&g| g == 0.0));
    assert!(
        grad[layout.value_range()].iter().any(|&g| g != 0.0),
        "the value network still learns"
    );
}

#[test]
fn gae_and_classic_match_hand_computation_across_termination_and_truncation() {
    // Steps: 0 → 1 (continues), 1 terminates, 2 → 3 (continues), 3 truncated (final obs V = 4),
    // 4 is the rollout's cut (next obs V = 6).
    let rewards = [1.0f32, 2.0, 3.0, 4.0, 5.0];
    let values = [10.0f32, 20.0, 30.0, 40.0, 50.0];
    let terminated = [false, true, false, false, false];
    let truncated = [false, false, false, true, false];
    let (next_values, continues) = bootstrap(&terminated, &truncated, &values, &[4.0], 6.0);
    assert_eq!(next_values, vec![20.0, 0.0, 40.0, 4.0, 6.0]);
    assert_eq!(continues, vec![true, false, true, false, false]);
    let (g, l) = (0.9f64, 0.5f64);
    let d: Vec<f64> = (0..5)
        .map(|t| rewards[t] as f64 + g * next_values[t] as f64 - values[t] as f64)
        .collect();
    // by hand: d = [9, -18, 9, -32.4, -39.6]
    let want_gae = [d[0] + g * l * d[1], d[1], d[2] + g * l * d[3], d[3], d[4]];
    let got = gae(&rewards, &values, &next_values, &continues, g, l);
    for t in 0..5 {
        assert!(
            (got[t] as f64 - want_gae[t]).abs() < 1e-4,
            "gae t={t}: {} vs {}",
            got[t],
            want_gae[t]
        );
    }
    // Rewards-to-go: G4 = 5 + .9·6, G3 = 4 + .9·4, G2 = 3 + .9·G3, G1 = 2, G0 = 1 + .9·G1.
    let g3 = 4.0 + 0.9 * 4.0;
    let want_g = [1.0 + 0.9 * 2.0, 2.0, 3.0 + 0.9 * g3, g3, 5.0 + 0.9 * 6.0];
    let got = classic(&rewards, &values, &next_values, &continues, g);
    for t in 0..5 {
        let want = want_g[t] - values[t] as f64;
        assert!(
            (got[t] as f64 - want).abs() < 1e-4,
            "classic t={t}: {} vs {want}",
            got[t]
        );
    }
    // Classic is GAE with λ = 1.
    let lambda1 = gae(&rewards, &values, &next_values, &continues, g, 1.0);
    assert!(got.iter().zip(&lambda1).all(|(a, b)| (a - b).abs() < 1e-4));
}

#[test]
fn a_step_that_terminates_at_the_time_limit_is_not_bootstrapped() {
    let (next_values, _) = bootstrap(&[true], &[true], &[1.0], &[99.0], 7.0);
    assert_eq!(next_values, vec![0.0]);
}

#[test]
fn one_adam_step_matches_hand_computation() {
    let mut adam = Adam::new(2);
    let mut params = [1.0f32, -2.0];
    adam.step(&mut params, &[0.5, -0.1], 0.1);
    // m̂ = g, v̂ = g²  ⇒  step = lr · g / (|g| + ε)
    let want = [
        1.0 - 0.1 * 0.5 / (0.5 + 1e-5),
        -2.0 + 0.1 * 0.1 / (0.1 + 1e-5),
    ];
    for i in 0..2 {
        assert!(
            (params[i] as f64 - want[i]).abs() < 1e-6,
            "{} vs {}",
            params[i],
            want[i]
        );
    }
    // Second step, by the formulas: m = β1 m + (1-β1) g, v = β2 v + (1-β2) g², bias-corrected.
    adam.step(&mut params, &[0.2, 0.3], 0.1);
    let (b1, b2) = (0.9f64, 0.999f64);
    let m = (b1 * 0.1 * 0.5 + 0.1 * 0.2) / (1.0 - b1 * b1);
    let v = (b2 * 0.001 * 0.25 + 0.001 * 0.04) / (1.0 - b2 * b2);
    let want0 = want[0] - 0.1 * m / (v.sqrt() + 1e-5);
    assert!(
        (params[0] as f64 - want0).abs() < 1e-5,
        "{} vs {want0}",
        params[0]
    );
}

#[test]
fn approx_kl_estimates_the_closed_form_kl_for_small_shifts() {
    let mut rng = Pcg64::seed_from_u64(11);
    let (mean_old, ls_old) = ([0.0f32, 0.3, -0.2], [0.0f32, -0.5, 0.2]);
    for shift in [0.02f32, 0.05, 0.1] {
        let mean_new = mean_old.map(|m| m + shift);
        let ls_new = ls_old.map(|l| l - shift / 2.0);
        let n = 200_000;
        let mut old = Vec::with_capacity(n);
        let mut new = Vec::with_capacity(n);
        let mut a = [0.0f32; 3];
        for _ in 0..n {
            gaussian::sample(&mean_old, &ls_old, &mut rng, &mut a);
            old.push(gaussian::log_prob(&mean_old, &ls_old, &a));
            new.push(gaussian::log_prob(&mean_new, &ls_new, &a));
        }
        let (est, _) = approx_kl(&old, &new, 0.2);
        let exact = gaussian::kl(&mean_old, &ls_old, &mean_new, &ls_new);
        assert!(
            (est - exact).abs() < 0.08 * exact + 2e-5,
            "shift {shift}: estimate {est} vs closed form {exact}"
        );
    }
}

#[test]
fn a_non_finite_loss_skips_the_step_and_keeps_the_weights() {
    use learner::{KlLimit, Learner};
    use protocol::config::PpoConfig;
    let config = PpoConfig {
        rollout_len: 256,
        batch_size: 64,
        normalize_reward: false,
        ..PpoConfig::default()
    };
    let mut rollout = learner::bench::synthetic_rollout(256, 11, 3, 1);
    rollout.rewards[10] = f32::NAN; // poisons the advantages of its episode
    let mut l = Learner::new(&config, 11, 3);
    let before = l.params.clone();
    let stats = l.update(std::slice::from_ref(&rollout), &mut KlLimit(f64::INFINITY));
    assert!(
        stats.skipped_steps > 0,
        "non-finite minibatches are counted"
    );
    assert!(
        l.params.iter().all(|p| p.is_finite()),
        "no NaN reaches the weights"
    );
    assert_ne!(l.params, before, "finite minibatches still step");
}

/// 40 steps of one stream (obs 3, act 2) with a termination and a truncation.
fn stream() -> policy::rollout::Rollout {
    let mut rng = Pcg64::seed_from_u64(11);
    let mut r = policy::rollout::Rollout::new(0, 0, 3, 2);
    for t in 0..40 {
        r.obs
            .extend((0..3).map(|k| 2.0 + k as f32 + rng.sample::<f32, _>(StandardNormal)));
        r.actions
            .extend((0..2).map(|_| rng.sample::<f32, _>(StandardNormal)));
        r.log_probs
            .push(-2.0 + 0.1 * rng.sample::<f32, _>(StandardNormal));
        r.rewards
            .push(1.0 + 0.5 * rng.sample::<f32, _>(StandardNormal));
        r.terminated.push(t == 13);
        r.truncated.push(t == 29);
    }
    r.final_obs = vec![3.0, 4.0, 5.0];
    r.next_obs = vec![2.5, 3.5, 4.5];
    r.episode_returns = vec![14.0, 16.0];
    r.episode_lengths = vec![14, 16];
    r
}

#[test]
fn a_rollout_is_normalized_with_the_statistics_it_was_collected_with() {
    use learner::ppo::{KlLimit, Learner};
    let config = protocol::config::PpoConfig {
        rollout_len: 40,
        batch_size: 20,
        ..Default::default()
    };
    let learner = Learner::new(&config, 3, 2);
    let r = stream();
    let current = learner::Behaviour {
        version: learner.iteration,
        obs: learner.snapshot().obs,
    };
    let identity = &current.obs;
    assert!(identity.inv_std.iter().all(|&s| s == 1.0) && identity.mean.iter().all(|&m| m == 0.0));
    let mut a = learner.clone();
    a.update(std::slice::from_ref(&r), &mut KlLimit(f64::INFINITY));
    let mut b = learner.clone();
    b.update_with(
        std::slice::from_ref(&r),
        std::slice::from_ref(&current),
        &mut KlLimit(f64::INFINITY),
    );
    assert_eq!(
        a.params, b.params,
        "the current statistics: the same update"
    );
    // Statistics of an older snapshot: the update must see (x − mean) · inv_std, which with the
    // identity statistics of a fresh learner is what a pre-normalized rollout gives.
    let old = policy::normalizer::ObsStats {
        enabled: true,
        mean: vec![2.0, 3.0, 4.0],
        inv_std: vec![0.5, 1.0, 2.0],
    };
    let mut c = learner.clone();
    let collected_with = learner::Behaviour {
        version: learner.iteration,
        obs: old.clone(),
    };
    c.update_with(
        std::slice::from_ref(&r),
        std::slice::from_ref(&collected_with),
        &mut KlLimit(f64::INFINITY),
    );
    let pre = |v: &[f32]| {
        let mut out = vec![0.0; v.len()];
        for (o, x) in out.chunks_exact_mut(3).zip(v.chunks_exact(3)) {
            old.normalize(x, o);
        }
        out
    };
    let mut normalized = r.clone();
    normalized.obs = pre(&r.obs);
    normalized.final_obs = pre(&r.final_obs);
    normalized.next_obs = pre(&r.next_obs);
    let mut d = learner.clone();
    d.update(&[normalized], &mut KlLimit(f64::INFINITY));
    assert_ne!(c.params, a.params);
    assert_eq!(c.params, d.params, "normalized with the given statistics");
}

/// Two streams, as two actors would send them.
fn two_streams() -> Vec<policy::rollout::Rollout> {
    let mut b = stream();
    b.actor = 1;
    b.rewards.iter_mut().for_each(|r| *r = -*r);
    b.obs.reverse();
    vec![stream(), b]
}

fn update_of(
    config: &protocol::config::PpoConfig,
    threads: usize,
    gate: f64,
) -> (learner::Learner, learner::UpdateStats) {
    update_on(config, learner::Threads::of(threads), gate)
}

fn update_on(
    config: &protocol::config::PpoConfig,
    threads: learner::Threads,
    gate: f64,
) -> (learner::Learner, learner::UpdateStats) {
    let mut l = learner::Learner::new(config, 3, 2);
    l.threads = threads;
    let mut stats = Default::default();
    for _ in 0..3 {
        stats = l.update(&two_streams(), &mut learner::KlLimit(gate));
    }
    (l, stats)
}

#[test]
fn the_two_thread_update_equals_the_one_thread_update_bit_for_bit() {
    use protocol::config::GradClip;
    // Per network, and one norm over both at a limit it reaches (the threads swap norms).
    for (grad_clip, max_grad) in [(GradClip::PerNetwork, 0.5), (GradClip::Joint, 0.05)] {
        let config = protocol::config::PpoConfig {
            rollout_len: 80,
            batch_size: 16,
            grad_clip,
            max_grad,
            ..Default::default()
        };
        for gate in [f64::INFINITY, 1e-4] {
            let (a, sa) = update_of(&config, 2, gate);
            let (b, sb) = update_of(&config, 1, gate);
            assert_eq!(a.params, b.params, "{grad_clip:?}, gate {gate}");
            assert_eq!(a.adam, b.adam);
            assert_eq!(sa, sb);
            if gate < 1.0 {
                assert!(sa.kl_early_stop, "the gate stopped the epochs early");
            }
        }
    }
}

#[test]
fn the_two_thread_update_equals_the_one_thread_update_at_hoppers_size_and_wide() {
    // Two 1000-step streams: the KL pass splits at column 960, mid-batch, as in a real run.
    let rollouts: Vec<_> = (0..2)
        .map(|i| {
            let mut r = learner::bench::synthetic_rollout(1000, 11, 3, 5 + i);
            r.actor = i as u32;
            r
        })
        .collect();
    let joint = protocol::config::GradClip::Joint;
    for (hidden, grad_clip) in [
        (vec![64, 64], protocol::config::GradClip::PerNetwork),
        (vec![256, 256], protocol::config::GradClip::PerNetwork),
        (vec![256, 256], joint),
    ] {
        let config = protocol::config::PpoConfig {
            rollout_len: 2000,
            n_updates_per_iteration: 2,
            policy_hidden: hidden.clone(),
            value_hidden: hidden,
            grad_clip,
            ..Default::default()
        };
        let run = |threads| {
            let mut l = learner::Learner::new(&config, 11, 3);
            l.threads = learner::Threads::of(threads);
            let stats = l.update(&rollouts, &mut learner::KlLimit(f64::INFINITY));
            (l.params, stats)
        };
        assert_eq!(run(2), run(1), "{:?}", config.policy_hidden);
    }
}

#[test]
fn joint_clipping_is_per_network_clipping_when_no_norm_reaches_the_limit_and_differs_below() {
    use protocol::config::{GradClip, PpoConfig};
    let base = PpoConfig {
        rollout_len: 80,
        batch_size: 16,
        ..Default::default()
    };
    let with = |grad_clip, max_grad| PpoConfig {
        grad_clip,
        max_grad,
        ..base.clone()
    };
    let (a, _) = update_of(&with(GradClip::Joint, 1e9), 2, f64::INFINITY);
    let (b, _) = update_of(&with(GradClip::PerNetwork, 1e9), 1, f64::INFINITY);
    assert_eq!(
        a.params, b.params,
        "no clipping takes place: the same steps"
    );
    let (c, _) = update_of(&with(GradClip::Joint, 0.05), 2, f64::INFINITY);
    let (d, _) = update_of(&with(GradClip::PerNetwork, 0.05), 2, f64::INFINITY);
    assert_ne!(c.params, d.params, "one norm over both clips otherwise");
    assert!(c.params.iter().all(|p| p.is_finite()));
}

/// Steps a..b of `r` as a Rollout of their own (what one chunk of it would carry).
fn piece(r: &policy::rollout::Rollout, a: usize, b: usize) -> policy::rollout::Rollout {
    let (o, d) = (r.obs_dim, r.act_dim);
    let trunc_before = |t: usize| r.truncated[..t].iter().filter(|&&x| x).count();
    let mut p = policy::rollout::Rollout::new(r.actor, r.policy_version, o, d);
    p.obs = r.obs[a * o..b * o].to_vec();
    p.actions = r.actions[a * d..b * d].to_vec();
    p.log_probs = r.log_probs[a..b].to_vec();
    p.rewards = r.rewards[a..b].to_vec();
    p.terminated = r.terminated[a..b].to_vec();
    p.truncated = r.truncated[a..b].to_vec();
    p.final_obs = r.final_obs[trunc_before(a) * o..trunc_before(b) * o].to_vec();
    p.next_obs = if b == r.len() {
        r.next_obs.clone()
    } else {
        r.obs[b * o..(b + 1) * o].to_vec()
    };
    p
}

#[test]
fn streams_read_in_parts_update_exactly_as_joined_rollouts() {
    use learner::ppo::{KlLimit, Learner};
    use policy::rollout::{AsStream, Stream};
    let config = protocol::config::PpoConfig {
        rollout_len: 80,
        batch_size: 20,
        ..Default::default()
    };
    let joined = two_streams();
    // The first stream as three chunks (cuts before and after its termination and truncation),
    // the second as two.
    let pieces = [
        vec![
            piece(&joined[0], 0, 13),
            piece(&joined[0], 13, 30),
            piece(&joined[0], 30, 40),
        ],
        vec![piece(&joined[1], 0, 29), piece(&joined[1], 29, 40)],
    ];
    let parts: Vec<Stream> = pieces
        .iter()
        .map(|ps| Stream {
            actor: ps[0].actor,
            parts: ps.iter().map(|p| p.stream().parts[0]).collect(),
        })
        .collect();
    let mut a = Learner::new(&config, 3, 2);
    let mut b = a.clone();
    for _ in 0..3 {
        let sa = a.update(&joined, &mut KlLimit(f64::INFINITY));
        let sb = b.update(&parts, &mut KlLimit(f64::INFINITY));
        assert_eq!(sa, sb, "the same figures");
    }
    assert_eq!(a.params, b.params, "the same weights");
    assert_eq!(a.obs_rms, b.obs_rms, "the same observation statistics");
}

/// A configuration where the value network's scale alone decides the value targets: raw rewards,
/// raw advantages, one full-batch step.
fn value_norm_config(normalize_value: bool) -> protocol::config::PpoConfig {
    protocol::config::PpoConfig {
        rollout_len: 80,
        batchify: false,
        batch_size: 80,
        n_updates_per_iteration: 1,
        normalize_reward: false,
        normalize_advantages: false,
        normalize_value,
        ..Default::default()
    }
}

/// The value network's output layer (64 → 1, its last 65 parameters) scaled by `k`.
fn scale_value_output(l: &mut learner::Learner, k: f32) {
    let end = l.layout.value_range().end;
    l.params[end - 65..end].iter_mut().for_each(|p| *p *= k);
}

#[test]
fn value_normalization_fits_returns_over_their_std_and_keeps_advantages_in_reward_units() {
    // With the returns' std at 2, a network whose outputs are half those of another sees the
    // same values in reward units: the same advantages, hence the same policy step, while its
    // own targets are the returns halved (a quarter of the squared error; powers of two are exact).
    let mut a = learner::Learner::new(&value_norm_config(true), 3, 2);
    a.return_rms.var[0] = 4.0;
    let mut b = learner::Learner::new(&value_norm_config(false), 3, 2);
    b.params = a.params.clone();
    scale_value_output(&mut b, 2.0);
    let sa = a.update(&two_streams(), &mut learner::KlLimit(f64::INFINITY));
    let sb = b.update(&two_streams(), &mut learner::KlLimit(f64::INFINITY));
    let split = a.layout.value_range().start;
    assert_eq!(a.params[..split], b.params[..split], "the same policy step");
    assert_eq!(sa.figures.policy_loss, sb.figures.policy_loss);
    assert_eq!(4.0 * sa.figures.value_loss, sb.figures.value_loss);
    assert_eq!(
        b.return_rms,
        policy::normalizer::RunningMeanStd::new(1),
        "off: untouched"
    );
    // Without it, b's value network would learn a's targets only if they were the same.
    let mut c = learner::Learner::new(&value_norm_config(false), 3, 2);
    c.params = a.params.clone();
    assert_ne!(
        c.update(&two_streams(), &mut learner::KlLimit(f64::INFINITY))
            .figures
            .value_loss,
        sa.figures.value_loss
    );
}

#[test]
fn with_value_normalization_the_two_thread_update_still_equals_the_one_thread_update() {
    // Three updates: from the second on σ ≠ 1, and recomputed epochs reuse the update's σ.
    let config = protocol::config::PpoConfig {
        rollout_len: 80,
        batch_size: 16,
        normalize_reward: false,
        normalize_value: true,
        recompute_advantages: true,
        ..Default::default()
    };
    let (a, sa) = update_of(&config, 2, f64::INFINITY);
    let (b, sb) = update_of(&config, 1, f64::INFINITY);
    assert!(
        a.return_rms.var[0] > 1.5,
        "the statistics moved: {:?}",
        a.return_rms
    );
    assert_eq!((a.params, a.return_rms, sa), (b.params, b.return_rms, sb));
}

#[test]
fn value_normalization_keeps_statistics_of_the_returns_in_reward_units() {
    // A zero value network: the returns are the λ-discounted reward sums of each episode piece.
    let mut l = learner::Learner::new(&value_norm_config(true), 3, 2);
    scale_value_output(&mut l, 0.0);
    // One stream: two_streams' rewards are of opposite signs, their returns' mean near 0.
    l.update(&[stream()], &mut learner::KlLimit(f64::INFINITY));
    let (gamma, lambda) = (l.config.gamma, l.config.gae_lambda);
    let mut returns = Vec::new();
    for r in [stream()] {
        let mut g = vec![0.0f64; r.rewards.len()];
        for t in (0..r.rewards.len()).rev() {
            let ends = r.terminated[t] || r.truncated[t] || t + 1 == r.rewards.len();
            let next = if ends { 0.0 } else { g[t + 1] };
            g[t] = r.rewards[t] as f64 + gamma * lambda * next;
        }
        returns.extend(g);
    }
    // Merged into the prior (mean 0, variance 1, count 1e-4) as running statistics merge.
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let var = returns.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / n;
    let total = 1e-4 + n;
    let want_mean = mean * n / total;
    let want_var = (1e-4 + var * n + mean * mean * 1e-4 * n / total) / total;
    let got = &l.return_rms;
    assert!((got.count - total).abs() < 1e-9, "{}", got.count);
    assert!(
        (got.mean[0] - want_mean).abs() < 1e-5 * want_mean.abs(),
        "{got:?} {want_mean}"
    );
    assert!(
        (got.var[0] - want_var).abs() < 1e-5 * want_var,
        "{got:?} {want_var}"
    );
}

/// `r`'s log-probs set to what `l`'s policy gives its actions, with `l`'s statistics.
fn collected_by(l: &learner::Learner, mut r: policy::rollout::Rollout) -> policy::rollout::Rollout {
    let (layout, stats) = (l.layout, l.snapshot().obs);
    let n = r.log_probs.len();
    let mut obs = DMatrix::<f32>::zeros(layout.obs_dim, n);
    for (raw, mut col) in r
        .obs
        .chunks_exact(layout.obs_dim)
        .zip(obs.column_iter_mut())
    {
        stats.normalize(raw, col.as_mut_slice());
    }
    let actions = DMatrix::from_column_slice(layout.act_dim, n, &r.actions);
    r.log_probs = log_probs_under(&layout, &l.params, &obs, &actions);
    r
}

#[test]
fn the_decoupled_objective_changes_only_stale_samples() {
    use learner::{Behaviour, KlLimit, Learner};
    use protocol::config::{LagObjective, PpoConfig};
    let config = |lag_objective| PpoConfig {
        rollout_len: 40,
        batch_size: 20,
        lag_objective,
        ..Default::default()
    };
    let trained = |objective, r: &policy::rollout::Rollout, version_behind: u64| {
        let mut l = Learner::new(&config(objective), 3, 2);
        l.update(&[stream()], &mut KlLimit(f64::INFINITY));
        let behaviour = Behaviour {
            version: l.iteration - version_behind,
            obs: l.snapshot().obs,
        };
        let r = r.clone();
        let stats = l.update_with(&[r], &[behaviour], &mut KlLimit(f64::INFINITY));
        (l.params, stats.figures.approx_kl)
    };
    let r = stream();
    // Samples of the current version: the decoupled objective is PPO's, to the bit.
    let (behaviour_now, _) = trained(LagObjective::Behaviour, &r, 0);
    assert_eq!(trained(LagObjective::Decoupled, &r, 0).0, behaviour_now);
    // "behaviour" ignores how old a sample is.
    assert_eq!(trained(LagObjective::Behaviour, &r, 1).0, behaviour_now);
    // Stale samples whose recorded log-probs are far from the current policy's: "decoupled"
    // takes ratios against the current policy instead, so it updates otherwise.
    let (decoupled_stale, _) = trained(LagObjective::Decoupled, &r, 1);
    assert_ne!(decoupled_stale, behaviour_now);
    // A stale rollout the current policy itself would have collected (its log-probs are the
    // current policy's): weights 1 and ratios from 1, the same update as an on-policy one, up
    // to the rounding of recomputing the log-probs.
    let mut l = Learner::new(&config(LagObjective::Decoupled), 3, 2);
    l.update(&[stream()], &mut KlLimit(f64::INFINITY));
    let own = collected_by(&l, stream());
    let (on_policy, kl_on) = trained(LagObjective::Behaviour, &own, 0);
    let (stale, kl_stale) = trained(LagObjective::Decoupled, &own, 1);
    let worst = on_policy
        .iter()
        .zip(&stale)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "largest parameter difference {worst}");
    assert!(
        (kl_on - kl_stale).abs() < 1e-6,
        "approx_kl {kl_on} vs {kl_stale}"
    );
}

/// Why pipelined Walker2d learned slowly: stale samples drawn with a wider std than the current
/// policy's, advantages that carry no signal at all. Clipped around the behaviour policy, the
/// tails (ratio < 1 − ε) pass gradient only where A > 0 and the centre (ratio > 1 + ε) only where
/// A < 0, and both push log_std back up towards the behaviour's; the decoupled objective (ratio
/// to the current policy, weighted by π_current / π_behaviour) has no such pull.
#[test]
fn clipping_around_a_stale_behaviour_policy_pulls_the_std_back_and_the_decoupled_objective_does_not()
 {
    let layout = PolicyLayout::new(1, 1, Activation::Tanh);
    let mut rng = Pcg64::seed_from_u64(3);
    let mut params = layout.init(1.0, &mut rng);
    let std_now = 0.9f32; // one update shrank it from the behaviour's 1
    params[layout.log_std_range()].fill(std_now.ln());
    let n = 20_000;
    let mut normal = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| rng.sample::<f32, _>(StandardNormal))
            .collect()
    };
    let obs = DMatrix::from_vec(1, n, normal(n));
    let mut cache = policy::mlp::ForwardCache::new(1, n);
    cache.input_mut(n).copy_from(&obs);
    layout
        .policy_shape()
        .forward(&params[layout.policy_range()], &mut cache);
    let mean: Vec<f32> = cache.output().as_slice().to_vec();
    let actions: Vec<f32> = mean.iter().zip(normal(n)).map(|(m, e)| m + e).collect();
    let lp = |log_std: f32, i: usize| gaussian::log_prob(&[mean[i]], &[log_std], &[actions[i]]);
    let behaviour: Vec<f32> = (0..n).map(|i| lp(0.0, i)).collect();
    let current: Vec<f32> = (0..n).map(|i| lp(std_now.ln(), i)).collect();
    let advantages = normal(n);
    let settings = LossSettings {
        clip: 0.2,
        ent_coeff: 0.0,
        learn_std: true,
        vf_coef: 1.0,
        vf_clip: None,
    };
    let log_std_grad = |old_log_probs: Vec<f32>, weights: Vec<f32>| {
        let mb = Minibatch {
            obs: obs.clone(),
            actions: DMatrix::from_vec(1, n, actions.clone()),
            old_log_probs,
            weights,
            advantages: advantages.clone(),
            returns: vec![0.0; n],
            old_values: vec![0.0; n],
        };
        let mut grad = vec![0.0f32; params.len()];
        let mut scratch = Scratch::new(&layout);
        loss_and_grad(
            &layout,
            &params,
            &mb,
            settings,
            &mut scratch,
            Some(&mut grad),
        );
        grad[layout.log_std_range()][0]
    };
    let around_behaviour = log_std_grad(behaviour.clone(), vec![1.0; n]);
    let weights = current
        .iter()
        .zip(&behaviour)
        .map(|(c, b)| (c - b).exp())
        .collect();
    let decoupled = log_std_grad(current, weights);
    // A descent step moves log_std by −lr · gradient: negative means wider.
    assert!(
        around_behaviour < -0.05,
        "behaviour-clipped: {around_behaviour}"
    );
    assert!(decoupled.abs() < 0.02, "decoupled: {decoupled}");
}

/// The configurations the data-parallel tests run: per-network and joint clipping at limits
/// they reach, value clipping, recomputed advantages, a KL gate that stops early, and a
/// minibatch size that leaves a short last minibatch (80 = 3 × 24 + 8).
fn data_parallel_cases() -> Vec<(protocol::config::PpoConfig, f64)> {
    use protocol::config::{GradClip, PpoConfig};
    let base = PpoConfig {
        rollout_len: 80,
        batch_size: 24,
        ..Default::default()
    };
    vec![
        (base.clone(), f64::INFINITY),
        (
            PpoConfig {
                grad_clip: GradClip::Joint,
                max_grad: 0.05,
                clip_vloss: true,
                ..base.clone()
            },
            f64::INFINITY,
        ),
        (
            PpoConfig {
                recompute_advantages: true,
                ent_coeff: 0.01,
                ..base.clone()
            },
            1e-4,
        ),
    ]
}

#[test]
fn the_data_parallel_update_on_one_thread_is_the_one_thread_update_bit_for_bit() {
    for (config, gate) in data_parallel_cases() {
        let (a, sa) = update_on(&config, learner::Threads::Data(1), gate);
        let (b, sb) = update_on(&config, learner::Threads::One, gate);
        assert_eq!((a.params, a.adam, sa), (b.params, b.adam, sb), "{config:?}");
    }
}

#[test]
fn the_data_parallel_update_is_reproducible_per_thread_count_and_close_to_one_thread() {
    for (config, gate) in data_parallel_cases() {
        let (one, one_stats) = update_on(&config, learner::Threads::One, gate);
        let scale = one.params.iter().fold(0.0f32, |m, p| m.max(p.abs()));
        for n in [2, 3] {
            let (a, sa) = update_on(&config, learner::Threads::Data(n), gate);
            let (b, sb) = update_on(&config, learner::Threads::Data(n), gate);
            assert_eq!(
                (&a.params, &a.adam, sa),
                (&b.params, &b.adam, sb),
                "{n} threads"
            );
            // Three updates of 3 × 4 minibatch steps: rounding apart, the same steps.
            let far = a
                .params
                .iter()
                .zip(&one.params)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(far <= 1e-4 * scale, "{n} threads: {far} from one thread's");
            assert_eq!(sa.figures.epochs_run, one_stats.figures.epochs_run);
            // Another order of sums: the bits differ (else the threads did not share the work).
            assert_ne!(a.params, one.params, "{n} threads");
        }
    }
}

#[test]
fn obs_norm_window_caps_the_learners_observation_count_and_inf_leaves_it() {
    use learner::ppo::{KlLimit, Learner};
    let streams = two_streams(); // two streams of 40 steps: 80 per update
    let figures = |window: f64| {
        let config = protocol::config::PpoConfig {
            rollout_len: 80,
            batch_size: 20,
            obs_norm_window: window,
            ..Default::default()
        };
        let mut l = Learner::new(&config, 3, 2);
        for _ in 0..3 {
            l.update(&streams, &mut KlLimit(f64::INFINITY));
        }
        l.obs_rms
    };
    assert_eq!(figures(50.0).count, 50.0, "capped after every stream joins");
    let all = figures(f64::INFINITY);
    assert!((all.count - 240.0).abs() < 1e-3, "every step counted");
    assert_eq!(
        figures(1e9),
        all,
        "a window wider than the run changes nothing"
    );
}
