//! The policy's parts against independent references.

use policy::gaussian;
use policy::layout::{HIDDEN, PolicyLayout};
use policy::mlp::{Activation, ForwardCache, fast_tanh};
use policy::normalizer::RunningMeanStd;
use rand::SeedableRng;
use rand_pcg::Pcg64;

#[test]
fn fast_tanh_is_within_a_few_ulp_of_tanh() {
    let mut worst: f64 = 0.0;
    for i in -200_000..=200_000 {
        let x = i as f32 * 1e-4; // [-20, 20]
        worst = worst.max((fast_tanh(x) as f64 - (x as f64).tanh()).abs());
    }
    assert!(worst < 5e-7, "max error {worst:e}");
    assert!(fast_tanh(f32::NAN).is_nan());
    assert_eq!(fast_tanh(f32::INFINITY), 1.0);
}

#[test]
fn layout_is_policy_then_log_std_then_value() {
    let layout = PolicyLayout::new(11, 3, Activation::Tanh);
    let policy = 11 * HIDDEN + HIDDEN + HIDDEN * HIDDEN + HIDDEN + HIDDEN * 3 + 3;
    let value = 11 * HIDDEN + HIDDEN + HIDDEN * HIDDEN + HIDDEN + HIDDEN + 1;
    assert_eq!(layout.policy_range(), 0..policy);
    assert_eq!(layout.log_std_range(), policy..policy + 3);
    assert_eq!(layout.value_range(), policy + 3..policy + 3 + value);
    let relu = PolicyLayout {
        activation: Activation::Relu,
        ..layout
    };
    assert_ne!(layout.layout_hash(), relu.layout_hash());
}

#[test]
fn initialization_is_orthogonal_with_the_documented_gains() {
    let layout = PolicyLayout::new(11, 3, Activation::Tanh);
    let params = layout.init(0.5, &mut Pcg64::seed_from_u64(3));
    assert!(
        params[layout.log_std_range()]
            .iter()
            .all(|&ls| (ls - 0.5f32.ln()).abs() < 1e-7)
    );
    let check = |shape: policy::mlp::MlpShape, base: usize, gains: [f64; 3]| {
        for (layer, gain) in shape.layers().iter().zip(gains) {
            let w = nalgebra::DMatrix::from_fn(layer.outputs, layer.inputs, |i, j| {
                params[base + layer.weight + i + j * layer.outputs] as f64
            });
            // Orthonormal rows or columns, whichever are fewer, scaled by the gain.
            let gram = if layer.outputs <= layer.inputs {
                &w * w.transpose()
            } else {
                w.transpose() * &w
            };
            let eye = nalgebra::DMatrix::<f64>::identity(gram.nrows(), gram.ncols()) * gain * gain;
            assert!(
                (gram - eye).abs().max() < 1e-5,
                "layer {layer:?} not orthogonal with gain {gain}"
            );
            let bias = &params[base + layer.bias..base + layer.bias + layer.outputs];
            assert!(bias.iter().all(|&b| b == 0.0));
        }
    };
    let s2 = 2f64.sqrt();
    check(layout.policy_shape(), 0, [s2, s2, 0.01]);
    check(
        layout.value_shape(),
        layout.value_range().start,
        [s2, s2, 1.0],
    );
}

#[test]
fn batched_forward_equals_a_per_sample_reference() {
    for activation in [Activation::Tanh, Activation::Relu] {
        let layout = PolicyLayout::new(5, 2, activation);
        let mut params = layout.init(1.0, &mut Pcg64::seed_from_u64(1));
        // Non-zero biases, so their broadcast is checked too.
        for (i, p) in params.iter_mut().enumerate() {
            *p += ((i % 7) as f32 - 3.0) * 0.01;
        }
        let shape = layout.policy_shape();
        let batch = 9;
        let mut cache = ForwardCache::new(5, batch);
        let x: Vec<f32> = (0..5 * batch)
            .map(|i| ((i * 37 % 19) as f32 - 9.0) * 0.2)
            .collect();
        cache.input_mut(batch).as_mut_slice().copy_from_slice(&x);
        shape.forward(&params, &mut cache);
        for s in 0..batch {
            let mut h: Vec<f64> = x[s * 5..s * 5 + 5].iter().map(|&v| v as f64).collect();
            let layers = shape.layers();
            for (li, l) in layers.iter().enumerate() {
                let mut out = vec![0.0f64; l.outputs];
                for (o, value) in out.iter_mut().enumerate() {
                    *value = params[l.bias + o] as f64
                        + (0..l.inputs)
                            .map(|i| params[l.weight + o + i * l.outputs] as f64 * h[i])
                            .sum::<f64>();
                    if li + 1 < layers.len() {
                        *value = match activation {
                            Activation::Tanh => value.tanh(),
                            Activation::Relu => value.max(0.0),
                        };
                    }
                }
                h = out;
            }
            // The one-sample path (an actor's step) too.
            let mut single = ForwardCache::new(5, 1);
            single
                .input_mut(1)
                .as_mut_slice()
                .copy_from_slice(&x[s * 5..s * 5 + 5]);
            shape.forward(&params, &mut single);
            for (o, want) in h.iter().enumerate() {
                let got = cache.output()[(o, s)] as f64;
                assert!(
                    (got - want).abs() < 1e-5,
                    "{activation:?} sample {s} out {o}: {got} vs {want}"
                );
                let one = single.output()[(o, 0)] as f64;
                assert!(
                    (one - want).abs() < 1e-5,
                    "{activation:?} batch-1 sample {s} out {o}: {one} vs {want}"
                );
            }
        }
    }
}

#[test]
fn gaussian_log_prob_and_entropy_match_the_formulas() {
    let (mean, log_std, a) = ([0.5f32, -1.0], [0.1f32, -0.3], [0.2f32, -0.4]);
    let mut want = 0.0f64;
    for i in 0..2 {
        let sd = (log_std[i] as f64).exp();
        want += -((a[i] - mean[i]) as f64).powi(2) / (2.0 * sd * sd)
            - sd.ln()
            - 0.5 * (2.0 * std::f64::consts::PI).ln();
    }
    assert!((gaussian::log_prob(&mean, &log_std, &a) as f64 - want).abs() < 1e-6);
    let h: f64 = log_std
        .iter()
        .map(|&ls| 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln() + ls as f64)
        .sum();
    assert!((gaussian::entropy(&log_std) as f64 - h).abs() < 1e-6);
}

#[test]
fn sampling_has_the_policy_mean_and_std() {
    let mut rng = Pcg64::seed_from_u64(9);
    let (mean, log_std) = ([1.5f32], [0.4f32.ln()]);
    let mut a = [0.0f32];
    let n = 100_000;
    let (mut s, mut s2) = (0.0f64, 0.0f64);
    for _ in 0..n {
        gaussian::sample(&mean, &log_std, &mut rng, &mut a);
        s += a[0] as f64;
        s2 += (a[0] as f64).powi(2);
    }
    let m = s / n as f64;
    let sd = (s2 / n as f64 - m * m).sqrt();
    assert!(
        (m - 1.5).abs() < 0.01 && (sd - 0.4).abs() < 0.01,
        "mean {m}, std {sd}"
    );
}

#[test]
fn a_capped_count_weighs_new_batches_as_if_only_the_window_had_been_seen() {
    // By hand: 8 zeros, the count capped at 4, then 4 twos: the twos weigh 4 / (4 + 4), so the
    // mean is 1 and the variance (0·4 + 0·4 + 2²·4·4/8) / 8 = 1; uncapped they weigh 4 / 12.
    let mut capped = RunningMeanStd::new(1);
    let mut uncapped = RunningMeanStd::new(1);
    for rms in [&mut capped, &mut uncapped] {
        rms.update(&[0.0; 8]);
    }
    capped.cap_count(4.0);
    uncapped.cap_count(f64::INFINITY);
    assert!(
        (uncapped.count - 8.0).abs() < 1e-3,
        "inf leaves the count as it is"
    );
    assert_eq!(capped.count, 4.0);
    for rms in [&mut capped, &mut uncapped] {
        rms.update(&[2.0; 4]);
    }
    // The 1e-4 prior count (variance 1) leaves ~1e-5 in the variance.
    assert!((capped.mean[0] - 1.0).abs() < 1e-12 && (capped.var[0] - 1.0).abs() < 1e-4);
    assert!((uncapped.mean[0] - 2.0 * 4.0 / 12.0).abs() < 1e-5);
}

#[test]
fn running_mean_std_merges_batches_like_one_pass() {
    let data: Vec<f32> = (0..300)
        .map(|i| ((i * 53 % 101) as f32) * 0.1 - 3.0)
        .collect();
    let mut rms = RunningMeanStd::new(3);
    for chunk in data.chunks(3 * 17) {
        rms.update(chunk);
    }
    for d in 0..3 {
        let col: Vec<f64> = data.iter().skip(d).step_by(3).map(|&x| x as f64).collect();
        let n = col.len() as f64;
        let mean = col.iter().sum::<f64>() / n;
        let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        // The 1e-4 prior count shifts the figures by ~1e-6.
        assert!(
            (rms.mean[d] - mean).abs() < 1e-4 && (rms.var[d] - var).abs() < 1e-3,
            "dim {d}"
        );
    }
    let stats = rms.obs_stats(true);
    let mut out = [0.0f32; 3];
    stats.normalize(&[1e6, -1e6, rms.mean[2] as f32], &mut out);
    assert_eq!(
        &out[..2],
        &[10.0, -10.0],
        "normalized observations are clipped to ±10"
    );
    assert!(out[2].abs() < 1e-5);
}

#[test]
fn model_file_round_trips_and_reads_as_pytorch_linear_layers() {
    use policy::layout::Widths;
    model_round_trip(PolicyLayout::new(5, 2, Activation::Tanh));
    model_round_trip(PolicyLayout {
        policy_hidden: Widths::new(&[32, 16, 8]).expect("widths"),
        value_hidden: Widths::new(&[24]).expect("widths"),
        ..PolicyLayout::new(5, 2, Activation::Tanh)
    });
}

fn model_round_trip(layout: PolicyLayout) {
    use policy::export::{ModelInfo, load_model, save_model};
    use policy::snapshot::{PolicySnapshot, Sampler};
    use safetensors::SafeTensors;

    let mut params = layout.init(0.3, &mut Pcg64::seed_from_u64(4));
    for (i, p) in params.iter_mut().enumerate() {
        *p += ((i % 5) as f32 - 2.0) * 0.02;
    }
    let mut rms = RunningMeanStd::new(5);
    rms.update(&(0..50).map(|i| (i % 7) as f32 * 0.3).collect::<Vec<_>>());
    let snapshot = PolicySnapshot {
        version: 7,
        layout,
        params,
        obs: rms.obs_stats(true),
    };
    let info = ModelInfo {
        task: "Hopper".into(),
        policy_version: 7,
        global_step: 1234,
        config_hash: 0xabc,
        task_hash: Some("00ab".into()),
        evaluation: Some(policy::export::Evaluation {
            return_mean: 3_123.456_789_012_3,
            return_std: 0.1 + 0.2,
            length_mean: 1000.0,
            episodes: 10,
        }),
    };
    let path = std::env::temp_dir().join(format!("ppo-model-{}.safetensors", std::process::id()));
    save_model(&path, &snapshot, &rms, &info).expect("save");
    let (loaded, loaded_rms, loaded_info) = load_model(&path).expect("load");
    assert_eq!(loaded, snapshot, "the snapshot survives the file exactly");
    assert_eq!(loaded_rms, rms);
    assert_eq!(loaded_info, info);

    // Independently of our layout: the tensors as a PyTorch user sees them, y = W x + b with W
    // [out, in] row-major, tanh between layers, obs normalized by mean/var.
    let bytes = std::fs::read(&path).expect("read");
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    // The depth as a PyTorch user finds it: the metadata's widths.
    let (_, header) = SafeTensors::read_metadata(&bytes).expect("header");
    let meta = header.metadata().clone().expect("metadata");
    let depth = |key: &str| meta[key].split(',').count();
    let (policy_depth, value_depth) = (depth("policy_hidden"), depth("value_hidden"));
    let f32s = |name: &str| -> Vec<f32> {
        st.tensor(name)
            .expect(name)
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
            .collect()
    };
    let f64s = |name: &str| -> Vec<f64> {
        st.tensor(name)
            .expect(name)
            .data()
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8")))
            .collect()
    };
    let obs = [0.5f64, -1.0, 2.0, 0.1, -0.3];
    let (mean, var) = (f64s("obs_norm.mean"), f64s("obs_norm.var"));
    let mut h: Vec<f64> = (0..5)
        .map(|i| ((obs[i] - mean[i]) / (var[i] + 1e-8).sqrt()).clamp(-10.0, 10.0))
        .collect();
    for layer in 0..=policy_depth {
        let (k, last) = (2 * layer, layer == policy_depth);
        let w = f32s(&format!("policy.{k}.weight"));
        let b = f32s(&format!("policy.{k}.bias"));
        let shape = st
            .tensor(&format!("policy.{k}.weight"))
            .expect("w")
            .shape()
            .to_vec();
        let (out, inp) = (shape[0], shape[1]);
        h = (0..out)
            .map(|o| {
                let y = b[o] as f64 + (0..inp).map(|i| w[o * inp + i] as f64 * h[i]).sum::<f64>();
                if last { y } else { y.tanh() }
            })
            .collect();
    }
    let ours = Sampler::new(&layout).mean(&snapshot, &obs).to_vec();
    for (a, b) in ours.iter().zip(&h) {
        assert!(
            (*a as f64 - b).abs() < 1e-5,
            "ours {a} vs PyTorch layout {b}"
        );
    }
    assert_eq!(f32s("log_std"), snapshot.log_std());
    let last_width = meta["value_hidden"]
        .rsplit(',')
        .next()
        .and_then(|w| w.parse::<usize>().ok())
        .expect("a width");
    assert_eq!(
        st.tensor(&format!("value.{}.weight", 2 * value_depth))
            .expect("value head")
            .shape(),
        &[1, last_width]
    );
    std::fs::write(&path, b"not a model").expect("write");
    assert!(load_model(&path).is_err(), "a damaged file is refused");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn torch_default_init_draws_weights_and_biases_as_nn_linear() {
    use policy::layout::WeightInit;
    // torch.nn.Linear.reset_parameters: kaiming_uniform_(a=√5) gives bound
    // gain·√(3/fan_in) with gain = √(2/(1+a²)) = √(1/3), i.e. 1/√fan_in; the bias U(±1/√fan_in).
    let mut layout = PolicyLayout::new(17, 6, Activation::Relu);
    layout.policy_hidden = policy::layout::Widths::new(&[256, 256]).unwrap();
    let params = layout.init_with(WeightInit::Torch, 0.5, &mut Pcg64::seed_from_u64(9));
    let shape = layout.policy_shape();
    for l in shape.layers() {
        let bound = 1.0 / (l.inputs as f32).sqrt();
        let range = &params[layout.policy_range()];
        let w = &range[l.weight..l.weight + l.inputs * l.outputs];
        let b = &range[l.bias..l.bias + l.outputs];
        assert!(w.iter().chain(b).all(|x| x.abs() <= bound));
        // U(−c, c) has variance c²/3.
        let var = w.iter().map(|x| (x * x) as f64).sum::<f64>() / w.len() as f64;
        let want = (bound * bound) as f64 / 3.0;
        assert!(
            (var / want - 1.0).abs() < 0.1,
            "{} → {}: var {var}, want {want}",
            l.inputs,
            l.outputs
        );
        assert!(b.iter().any(|&x| x != 0.0), "biases are drawn, not zero");
    }
    assert!(
        params[layout.log_std_range()]
            .iter()
            .all(|&x| x == 0.5f64.ln() as f32)
    );
    // The orthogonal default draws as before: each network's MlpShape::init in turn.
    let mut rng = Pcg64::seed_from_u64(9);
    let mut before = layout.policy_shape().init(0.01, &mut rng);
    before.extend(std::iter::repeat_n(0.5f64.ln() as f32, layout.act_dim));
    before.extend(layout.value_shape().init(1.0, &mut rng));
    let now = layout.init_with(WeightInit::Orthogonal, 0.5, &mut Pcg64::seed_from_u64(9));
    assert_eq!(now, before);
}
