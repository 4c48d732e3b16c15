"""An independent numpy reference of one whole PPO update, for tests/tests/ppo_reference.rs.

Run through make_fixtures.sh (numpy in a throwaway venv). Written from the algorithm as README
states it, not from the Rust code: for each case it draws a network, optimizer state, running
statistics, two environment streams with terminations and truncations and the minibatch orders,
then computes in float64

  1. observations normalized with each stream's statistics (clipped to ±10),
  2. values of every state and of every bootstrap state (final observations of truncated steps,
     the observation after the cut),
  3. rewards scaled by the running std of the discounted return per stream, advantages (GAE or
     classic) per stream, returns = A + V,
  4. epochs of minibatch steps (with recompute_advantages, the states valued anew and step 3's
     advantages and returns recomputed from the same scaled rewards before each later epoch):
     advantages normalized per minibatch (unless normalize_advantages is off), the clipped surrogate with an
     entropy bonus, the value loss (optionally clipped), gradients by hand-written backprop,
     gradient clipping (each network or both together), Adam; the approximate KL and clip fraction
     over the whole batch after each epoch, and the KL stop,
  5. the observation statistics merged with each stream's raw observations,

and writes the inputs and everything the update leaves behind to tests/fixtures/ppo/update.json.
"""

import json
import pathlib
import sys

import numpy as np

OBS_CLIP = 10.0
REWARD_CLIP = 10.0
EPS_VAR = 1e-8
LOG_SQRT_2PI = 0.5 * np.log(2 * np.pi)
# Samples whose value loss took the clipped branch (a figure the script prints).
VALUE_CLIPPED = [0]


# ----- the flat parameter vector: [policy MLP | log_std | value MLP] ---------------------------

def mlp_sizes(obs_dim, hidden, outputs):
    return [obs_dim] + list(hidden) + [outputs]


def unflatten(flat, sizes):
    """Layers (W out×in, b) from the flat layout: W column-major (= Fortran order), then b."""
    layers, off = [], 0
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        w = flat[off:off + n_in * n_out].reshape((n_out, n_in), order="F")
        off += n_in * n_out
        b = flat[off:off + n_out]
        off += n_out
        layers.append((w, b))
    return layers, off


def flatten(layers):
    return np.concatenate([np.concatenate([w.flatten(order="F"), b]) for w, b in layers])


def split(params, case):
    p_sizes = mlp_sizes(case["obs_dim"], case["policy_hidden"], case["act_dim"])
    v_sizes = mlp_sizes(case["obs_dim"], case["value_hidden"], 1)
    policy, n_policy = unflatten(params, p_sizes)
    log_std = params[n_policy:n_policy + case["act_dim"]]
    value, _ = unflatten(params[n_policy + case["act_dim"]:], v_sizes)
    return policy, log_std, value


def join(policy, log_std, value):
    return np.concatenate([flatten(policy), log_std, flatten(value)])


# ----- networks ---------------------------------------------------------------------------------

def act(x, tanh):
    return np.tanh(x) if tanh else np.maximum(x, 0.0)


def act_grad(y, tanh):
    return 1.0 - y * y if tanh else (y > 0).astype(float)


def forward(layers, x, tanh):
    """x: batch × in. Returns every layer's output (the last is linear)."""
    outs = [x]
    for i, (w, b) in enumerate(layers):
        z = outs[-1] @ w.T + b
        outs.append(act(z, tanh) if i + 1 < len(layers) else z)
    return outs


def backward(layers, outs, d_out, tanh):
    """Gradients (dW, db) of each layer given d loss / d output (batch × out)."""
    grads = [None] * len(layers)
    delta = d_out
    for i in reversed(range(len(layers))):
        if i + 1 < len(layers):
            delta = delta * act_grad(outs[i + 1], tanh)
        grads[i] = (delta.T @ outs[i], delta.sum(axis=0))
        delta = delta @ layers[i][0]
    return grads


def log_prob(mean, log_std, actions):
    z = (actions - mean) / np.exp(log_std)
    return (-0.5 * z * z - log_std - LOG_SQRT_2PI).sum(axis=1)


# ----- statistics -------------------------------------------------------------------------------

def merge(stats, batch_mean, batch_var, batch_count):
    """Parallel merge of (mean, var, count) with a batch's, as Gymnasium's RunningMeanStd."""
    mean, var, count = stats
    total = count + batch_count
    delta = batch_mean - mean
    m2 = var * count + batch_var * batch_count + delta * delta * count * batch_count / total
    return mean + delta * batch_count / total, m2 / total, total


def normalize(raw, stats):
    mean = np.float32(stats[0]).astype(float)
    inv_std = np.float32(1.0 / np.sqrt(stats[1] + EPS_VAR)).astype(float)
    return np.clip((raw - mean) * inv_std, -OBS_CLIP, OBS_CLIP)


# ----- advantages -------------------------------------------------------------------------------

def advantages(stream, values, final_values, cut_value, rewards, cfg):
    """GAE or classic advantages of one stream. A step that terminated bootstraps nothing; one
    truncated by the time limit bootstraps V(final observation); the last step V(next_obs)."""
    n = len(rewards)
    term, trunc = stream["terminated"], stream["truncated"]
    finals = iter(final_values)
    next_v, cont = np.zeros(n), np.zeros(n, dtype=bool)
    for t in range(n):
        if trunc[t]:
            fv = next(finals)
            next_v[t] = 0.0 if term[t] else fv
        elif term[t]:
            next_v[t] = 0.0
        elif t + 1 < n:
            next_v[t], cont[t] = values[t + 1], True
        else:
            next_v[t] = cut_value
    adv = np.zeros(n)
    if cfg["advantage_calc"] == "gae":
        carry = 0.0
        for t in reversed(range(n)):
            delta = rewards[t] + cfg["gamma"] * next_v[t] - values[t]
            carry = delta + (cfg["gamma"] * cfg["gae_lambda"] * carry if cont[t] else 0.0)
            adv[t] = carry
    else:
        ret = 0.0
        for t in reversed(range(n)):
            ret = rewards[t] + cfg["gamma"] * (ret if cont[t] else next_v[t])
            adv[t] = ret - values[t]
    return adv


# ----- the update -------------------------------------------------------------------------------

def losses(policy, log_std, value, mb, cfg, tanh):
    """The minibatch's policy loss, entropy, value loss and the gradients of both networks."""
    obs, actions, old_lp, adv, ret, old_v = mb
    n = len(adv)
    p_outs = forward(policy, obs, tanh)
    mean = p_outs[-1]
    ratio = np.exp(log_prob(mean, log_std, actions) - old_lp)
    clip = cfg["clip"]
    unclipped, clipped = -adv * ratio, -adv * np.clip(ratio, 1 - clip, 1 + clip)
    policy_loss = np.maximum(unclipped, clipped).mean()
    d_lp = np.where(unclipped >= clipped, -adv * ratio / n, 0.0)
    std = np.exp(log_std)
    z = (actions - mean) / std
    d_mean = d_lp[:, None] * z / std
    d_log_std = (d_lp[:, None] * (z * z - 1.0)).sum(axis=0)
    entropy = (0.5 + LOG_SQRT_2PI + log_std).sum()
    g_policy = backward(policy, p_outs, d_mean, tanh)
    g_log_std = d_log_std - cfg["ent_coeff"] if cfg["learn_std"] else np.zeros_like(log_std)

    v_outs = forward(value, obs, tanh)
    v = v_outs[-1][:, 0]
    err = v - ret
    if cfg["clip_vloss"]:
        c = cfg["vf_clip"]
        err_c = old_v + np.clip(v - old_v, -c, c) - ret
        value_loss = 0.5 * np.maximum(err * err, err_c * err_c).mean()
        d_v = np.where(err * err >= err_c * err_c, err,
                       np.where(np.abs(v - old_v) < c, err_c, 0.0))
        VALUE_CLIPPED[0] += int((err * err < err_c * err_c).sum())
    else:
        value_loss = 0.5 * (err * err).mean()
        d_v = err
    g_value = backward(value, v_outs, (cfg["vf_coef"] * d_v / n)[:, None], tanh)
    return policy_loss, entropy, value_loss, (flatten(g_policy), g_log_std, flatten(g_value))


def adam_step(x, g, m, v, t, lr):
    m = 0.9 * m + 0.1 * g
    v = 0.999 * v + 0.001 * g * g
    x = x - lr / (1 - 0.9 ** t) * m / (np.sqrt(v) / np.sqrt(1 - 0.999 ** t) + 1e-5)
    return x, m, v


def update(case):
    cfg, state, streams = case["config"], case["state"], case["streams"]
    tanh = cfg["tanh_acts"]
    obs_dim, act_dim = case["obs_dim"], case["act_dim"]
    params = np.array(state["params"])
    policy, log_std, value = split(params, case)

    # 1-2. normalized observations and bootstrap states, values.
    obs, boot = [], []
    for s, stats in zip(streams, case["obs_stats"]):
        st = (np.array(stats["mean"]), np.array(stats["var"]))
        obs.append(normalize(np.array(s["obs"]).reshape(-1, obs_dim), st))
        finals = np.array(s["final_obs"]).reshape(-1, obs_dim)
        boot.append(normalize(np.vstack([finals, np.array(s["next_obs"])[None, :]]), st))
    v_of = [forward(value, o, tanh)[-1][:, 0] for o in obs]
    boot_v = [forward(value, b, tanh)[-1][:, 0] for b in boot]

    # 3. reward scaling per stream, advantages, returns.
    ret_stats = (np.array([state["return_mean"]]), np.array([state["return_var"]]),
                 state["return_count"])
    accum = {int(k): v for k, v in state["stream_returns"].items()}
    scaled_rewards = []
    for s in streams:
        rewards = []
        for t, r in enumerate(s["rewards"]):
            reset = s["terminated"][t] or (cfg["reward_norm_reset"] == "episode"
                                           and s["truncated"][t])
            acc = accum.get(s["actor"], 0.0) * cfg["gamma"] + r
            accum[s["actor"]] = 0.0 if reset else acc
            ret_stats = merge(ret_stats, np.array([acc]), np.zeros(1), 1.0)
            scaled = r / np.sqrt(ret_stats[1][0] + EPS_VAR)
            rewards.append(np.clip(scaled, -REWARD_CLIP, REWARD_CLIP))
        scaled_rewards.append(np.array(rewards))

    def estimate(v_of, boot_v):
        """Advantages, returns and values of the whole batch from each stream's values."""
        adv = [advantages(s, v, bv[:-1], bv[-1], r, cfg)
               for s, v, bv, r in zip(streams, v_of, boot_v, scaled_rewards)]
        adv, values = np.concatenate(adv), np.concatenate(v_of)
        return adv, adv + values, values

    adv, returns, values = estimate(v_of, boot_v)
    first = (adv, returns)
    obs_streams = obs
    obs = np.vstack(obs)
    actions = np.concatenate([np.array(s["actions"]) for s in streams]).reshape(-1, act_dim)
    old_lp = np.concatenate([np.array(s["log_probs"]) for s in streams])

    # 4. epochs.
    iterations = cfg["total_timesteps"] // cfg["rollout_len"]
    frac = min(state["iteration"] / iterations, 1.0)
    lr = cfg["lr"] + (cfg["min_lr"] - cfg["lr"]) * frac
    std_mean = np.exp(log_std).mean()
    m, v2 = np.array(state["adam_m"]), np.array(state["adam_v"])
    t0 = state["adam_t"]
    k, clipped_steps = 0, 0
    figures, epochs_run, kl_stop = {}, 0, False
    for e, order in enumerate(case["orders"]):
        if e > 0 and cfg.get("recompute_advantages", False):
            # Before each later epoch: the states valued anew, advantages from the same rewards.
            adv, returns, values = estimate(
                [forward(value, o, tanh)[-1][:, 0] for o in obs_streams],
                [forward(value, b, tanh)[-1][:, 0] for b in boot])
        sums = {"policy": 0.0, "entropy": 0.0, "value": 0.0}
        steps = 0
        for start in range(0, len(order), cfg["batch_size"]):
            idx = np.array(order[start:start + cfg["batch_size"]])
            k += 1
            a = adv[idx]
            if cfg.get("normalize_advantages", True):
                a = (a - a.mean()) / (a.std() + 1e-8)
            mb = (obs[idx], actions[idx], old_lp[idx], a, returns[idx], values[idx])
            pl, ent, vl, (gp, gls, gv) = losses(policy, log_std, value, mb, cfg, tanh)
            g_pol, g_val = np.concatenate([gp, gls]), gv
            if cfg["clip_grad"]:
                if cfg["grad_clip"] == "joint":
                    norms = [np.sqrt((g_pol ** 2).sum() + (g_val ** 2).sum())] * 2
                else:
                    norms = [np.sqrt((g_pol ** 2).sum()), np.sqrt((g_val ** 2).sum())]
                coefs = [cfg["max_grad"] / (nm + 1e-6) for nm in norms]
                clipped_steps += sum(c < 1.0 for c in coefs)
                g_pol = g_pol * min(coefs[0], 1.0)
                g_val = g_val * min(coefs[1], 1.0)
            x = join(policy, log_std, value)
            g = np.concatenate([g_pol, g_val])
            x, m, v2 = adam_step(x, g, m, v2, t0 + k, lr)
            policy, log_std, value = split(x, case)
            sums["policy"] += pl
            sums["entropy"] += ent
            sums["value"] += vl
            steps += 1
        mean = forward(policy, obs, tanh)[-1]
        log_ratio = log_prob(mean, log_std, actions) - old_lp
        ratio = np.exp(log_ratio)
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clip_frac = (np.abs(ratio - 1) > cfg["clip"]).mean()
        figures = {"policy_loss": sums["policy"] / steps, "entropy": sums["entropy"] / steps,
                   "value_loss": sums["value"] / steps, "approx_kl": approx_kl,
                   "clip_frac": clip_frac}
        epochs_run = e + 1
        if e + 1 < len(case["orders"]) and approx_kl > cfg.get("max_kl_divergence", np.inf):
            kl_stop = True
            break

    # 5. observation statistics, merged stream by stream.
    rms = (np.array(state["obs_mean"]), np.array(state["obs_var"]), state["obs_count"])
    if cfg["normalize_obs"]:
        for s in streams:
            raw = np.array(s["obs"]).reshape(-1, obs_dim)
            rms = merge(rms, raw.mean(axis=0), raw.var(axis=0), len(raw))
    return {
        "params": join(policy, log_std, value).tolist(),
        "adam_m": m.tolist(), "adam_v": v2.tolist(), "adam_t": t0 + k,
        "obs_mean": rms[0].tolist(), "obs_var": rms[1].tolist(), "obs_count": rms[2],
        "return_mean": float(ret_stats[0][0]), "return_var": float(ret_stats[1][0]),
        "return_count": ret_stats[2],
        "stream_returns": {str(k2): v3 for k2, v3 in sorted(accum.items())},
        "lr": lr, "std": std_mean, "grad_clipped_steps": int(clipped_steps), "epochs_run": epochs_run, "kl_early_stop": kl_stop,
        "advantages": first[0].tolist(), "returns": first[1].tolist(),
        **{name: float(x) for name, x in figures.items()},
    }


# ----- the cases --------------------------------------------------------------------------------

def stream(rng, actor, n, obs_dim, act_dim, terminations, truncations, lp_mean):
    """n steps of one environment with terminations and truncations at the given steps (a step
    may be both); raw observations off-centre so that normalization matters."""
    trunc = [t in truncations for t in range(n)]
    return {
        "actor": actor,
        "obs": (rng.normal(0.5, 2.0, (n, obs_dim))).ravel().tolist(),
        "actions": rng.normal(0.0, 1.0, (n, act_dim)).ravel().tolist(),
        "log_probs": (lp_mean + rng.normal(0.0, 0.3, n)).tolist(),
        "rewards": rng.normal(1.0, 2.0, n).tolist(),
        "terminated": [t in terminations for t in range(n)],
        "truncated": trunc,
        "final_obs": rng.normal(0.5, 2.0, (sum(trunc), obs_dim)).ravel().tolist(),
        "next_obs": rng.normal(0.5, 2.0, obs_dim).tolist(),
    }


def make_case(name, seed, cfg, obs_dim, act_dim, policy_hidden, value_hidden, lengths, kl_epoch):
    rng = np.random.default_rng(seed)
    case = {"name": name, "config": cfg, "obs_dim": obs_dim, "act_dim": act_dim,
            "policy_hidden": policy_hidden, "value_hidden": value_hidden}
    p_sizes = mlp_sizes(obs_dim, policy_hidden, act_dim)
    v_sizes = mlp_sizes(obs_dim, value_hidden, 1)
    layers = lambda sizes: [(rng.normal(0, 1 / np.sqrt(i), (o, i)), rng.normal(0, 0.1, o))
                            for i, o in zip(sizes[:-1], sizes[1:])]
    policy, value = layers(p_sizes), layers(v_sizes)
    log_std = rng.normal(-0.3, 0.2, act_dim)
    params = join(policy, log_std, value)
    n_params = len(params)
    prior_obs = rng.normal(0.3, 1.5, (50, obs_dim))
    streams = [
        stream(rng, 3, lengths[0], obs_dim, act_dim, {4, 13}, {9, 13}, -2.0),
        stream(rng, 7, lengths[1], obs_dim, act_dim, {11}, {5}, -2.0),
    ]
    # Behaviour log-probs near the current policy's, so ratios straddle the clip range.
    for s in streams:
        o = normalize(np.array(s["obs"]).reshape(-1, obs_dim),
                      (prior_obs.mean(axis=0), prior_obs.var(axis=0)))
        lp = log_prob(forward(policy, o, cfg["tanh_acts"])[-1], log_std,
                      np.array(s["actions"]).reshape(-1, act_dim))
        s["log_probs"] = (lp + rng.normal(0.0, 0.25, len(lp))).tolist()
    case["streams"] = streams
    case["state"] = {
        "params": params.tolist(),
        "adam_t": 6,
        "adam_m": rng.normal(0, 1e-2, n_params).tolist(),
        "adam_v": rng.uniform(1e-5, 1e-3, n_params).tolist(),
        "obs_mean": prior_obs.mean(axis=0).tolist(),
        "obs_var": prior_obs.var(axis=0).tolist(),
        "obs_count": 50.0 + 1e-4,
        "return_mean": 1.5, "return_var": 4.0, "return_count": 30.0,
        "stream_returns": {"3": 2.5, "7": -1.0},
        "iteration": 3,
    }
    current = {"mean": case["state"]["obs_mean"], "var": case["state"]["obs_var"]}
    older = {"mean": (prior_obs[:25].mean(axis=0)).tolist(),
             "var": (prior_obs[:25].var(axis=0)).tolist()}
    # The second stream of the second case was collected with older statistics (max_policy_lag > 0).
    case["obs_stats"] = [current, older if kl_epoch else current]
    total = sum(lengths)
    case["orders"] = [rng.permutation(total).tolist() for _ in range(cfg["n_updates_per_iteration"])]
    if kl_epoch:
        # A KL limit between the KL after epoch kl_epoch and the largest before it: the epochs
        # stop after epoch kl_epoch.
        kls = []
        for e in range(1, cfg["n_updates_per_iteration"] + 1):
            trial = dict(case, orders=case["orders"][:e])
            kls.append(update(trial)["approx_kl"])
        below = max(kls[:kl_epoch - 1], default=0.0)
        assert kls[kl_epoch - 1] > below, kls
        cfg["max_kl_divergence"] = (below + kls[kl_epoch - 1]) / 2
    VALUE_CLIPPED[0] = 0
    case["expected"] = update(case)
    print(f"{name}: the clipped value loss chosen for {VALUE_CLIPPED[0]} samples")
    return case


BASE = {
    "total_timesteps": 400, "rollout_len": 40, "gamma": 0.97, "gae_lambda": 0.9,
    "n_updates_per_iteration": 3, "clip": 0.2, "lr": 3e-3, "min_lr": 1e-4, "batchify": True,
    "batch_size": 10, "clip_grad": True, "max_grad": 0.5,
    "ent_coeff": 0.01, "learn_std": True, "std_start": 1.0, "std_end": 1.0,
    "normalize_obs": True, "normalize_reward": True, "chunk_len": 40,
}


def main(out_dir):
    cases = [
        make_case("gae_tanh_per_network", 11,
                  dict(BASE, advantage_calc="gae", grad_clip="per_network", vf_coef=0.5,
                       clip_vloss=False, vf_clip=0.2, tanh_acts=True, reward_norm_reset="episode",
                       policy_hidden=[5, 4], value_hidden=[6]),
                  3, 2, [5, 4], [6], [24, 16], None),
        make_case("classic_relu_joint_vclip_kl", 12,
                  dict(BASE, advantage_calc="classic", grad_clip="joint", vf_coef=0.7,
                       clip_vloss=True, vf_clip=0.005, tanh_acts=False,
                       reward_norm_reset="termination", n_updates_per_iteration=4,
                       policy_hidden=[6, 5], value_hidden=[4, 3]),
                  3, 2, [6, 5], [4, 3], [24, 16], 2),
        # Tianshou's and "What Matters in On-Policy RL"'s choices: advantages (and the values
        # the value loss is clipped around) recomputed before each later epoch, not normalized.
        make_case("gae_recompute_unnormalized_vclip", 13,
                  dict(BASE, advantage_calc="gae", grad_clip="per_network", vf_coef=0.25,
                       clip_vloss=True, vf_clip=0.05, tanh_acts=True, reward_norm_reset="episode",
                       recompute_advantages=True, normalize_advantages=False,
                       policy_hidden=[5, 4], value_hidden=[6, 5]),
                  3, 2, [5, 4], [6, 5], [24, 16], None),
    ]
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for c in cases:
        e = c["expected"]
        e.pop("value_clipped", None)
        print(f"{c['name']}: epochs {e['epochs_run']}, kl stop {e['kl_early_stop']}, "
              f"approx_kl {e['approx_kl']:.3g}, clip_frac {e['clip_frac']:.3g}, "
              f"gradients clipped {e['grad_clipped_steps']} times")
    (out / "update.json").write_text(json.dumps({"numpy": np.__version__, "cases": cases}) + "\n")


if __name__ == "__main__":
    main(sys.argv[1])
