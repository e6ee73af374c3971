"""PPO in the purejaxrl style, written against the gymnax API only (``env.reset(key, params)``,
``env.step(key, state, action, params)`` with auto-reset, ``env.action_space(params).n``,
``env.observation_space(params).shape``): ``make_train(config, env, env_params)`` returns one pure
``train(key)`` whose whole loop — rollouts of ``num_envs`` vmapped environments, GAE, clipped-surrogate
epochs over minibatches — is a single ``lax.scan``; ``jax.jit(train)`` compiles it once and
``jax.vmap(train)`` runs independent seeds. Actor and critic are separate tanh MLPs in plain jax.numpy,
optimised by optax Adam with gradient clipping and optional linear learning-rate annealing.

Episode returns are tracked inside the scan; ``metrics["episode_return"][u]`` is the mean return of the
episodes that ended during update ``u`` (NaN if none ended), ``metrics["episodes"][u]`` their count.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

DEFAULTS = dict(lr=2.5e-4, num_envs=64, num_steps=128, total_timesteps=500_000, update_epochs=4,
                num_minibatches=4, gamma=0.99, gae_lambda=0.95, clip_eps=0.2, ent_coef=0.01, vf_coef=0.5,
                max_grad_norm=0.5, hidden=64, anneal_lr=True)


# --------------------------------------------------------------------------------------------- networks

def mlp_init(key, sizes, last_scale):
    """Orthogonal init (gain √2 hidden, ``last_scale`` output), zero biases → list of (W, b)."""
    keys = jax.random.split(key, len(sizes) - 1)
    layers = []
    for i, (k, m, n) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        gain = last_scale if i == len(sizes) - 2 else jnp.sqrt(2.0)
        layers.append((jax.nn.initializers.orthogonal(gain)(k, (m, n), jnp.float32), jnp.zeros(n, jnp.float32)))
    return layers


def mlp_apply(layers, x):
    for w, b in layers[:-1]:
        x = jnp.tanh(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


def init_network(key, obs_dim: int, n_actions: int, hidden: int = 64):
    ka, kc = jax.random.split(key)
    return {"actor": mlp_init(ka, (obs_dim, hidden, hidden, n_actions), 0.01),
            "critic": mlp_init(kc, (obs_dim, hidden, hidden, 1), 1.0)}


def network(params, obs):
    """(logits, value) for a batch of flat observations."""
    return mlp_apply(params["actor"], obs), mlp_apply(params["critic"], obs)[..., 0]


def greedy_action(params, obs):
    return jnp.argmax(mlp_apply(params["actor"], obs), axis=-1)


# ----------------------------------------------------------------------------------------------- training

class Transition(NamedTuple):
    done: jax.Array
    action: jax.Array
    value: jax.Array
    reward: jax.Array
    log_prob: jax.Array
    obs: jax.Array


def make_train(config: dict, env, env_params):
    """Pure ``train(key) -> {"params", "metrics"}`` for ``config`` (keys of DEFAULTS; unknown keys refused)."""
    unknown = set(config) - set(DEFAULTS)
    if unknown:
        raise KeyError(f"unknown PPO config keys {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    c = {**DEFAULTS, **config}
    n_envs, n_steps = int(c["num_envs"]), int(c["num_steps"])
    n_updates = int(c["total_timesteps"]) // (n_envs * n_steps)
    batch = n_envs * n_steps
    mb = batch // int(c["num_minibatches"])
    if n_updates < 1 or mb < 1:
        raise ValueError("total_timesteps must cover one rollout and num_minibatches must divide the batch")
    obs_dim = int(jnp.prod(jnp.asarray(env.observation_space(env_params).shape)))
    n_actions = int(env.action_space(env_params).n)

    def schedule(count):
        frac = 1.0 - (count // (int(c["num_minibatches"]) * int(c["update_epochs"]))) / n_updates
        return c["lr"] * frac

    tx = optax.chain(optax.clip_by_global_norm(c["max_grad_norm"]),
                     optax.adam(schedule if c["anneal_lr"] else c["lr"], eps=1e-5))
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def loss_fn(params, tr, adv, targets):
        logits, value = network(params, tr.obs)
        logp_all = jax.nn.log_softmax(logits)
        logp = jnp.take_along_axis(logp_all, tr.action[:, None], -1)[:, 0]
        v_clip = tr.value + jnp.clip(value - tr.value, -c["clip_eps"], c["clip_eps"])
        v_loss = 0.5 * jnp.mean(jnp.maximum((value - targets) ** 2, (v_clip - targets) ** 2))
        ratio = jnp.exp(logp - tr.log_prob)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - c["clip_eps"], 1 + c["clip_eps"]) * adv))
        entropy = -jnp.mean(jnp.sum(jnp.exp(logp_all) * logp_all, -1))
        return pg + c["vf_coef"] * v_loss - c["ent_coef"] * entropy

    def train(key):
        key, k_net, k_env = jax.random.split(key, 3)
        params = init_network(k_net, obs_dim, n_actions, int(c["hidden"]))
        opt = tx.init(params)
        obs, env_state = v_reset(jax.random.split(k_env, n_envs), env_params)
        obs = obs.reshape(n_envs, -1)
        ep_ret = jnp.zeros(n_envs, jnp.float32)

        def env_step(carry, _):
            params, env_state, obs, ep_ret, key = carry
            key, k_act, k_step = jax.random.split(key, 3)
            logits, value = network(params, obs)
            action = jax.random.categorical(k_act, logits)
            log_prob = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)[:, 0]
            obs2, env_state, reward, done, _ = v_step(jax.random.split(k_step, n_envs), env_state, action, env_params)
            ep_ret = ep_ret + reward
            finished = (jnp.sum(jnp.where(done, ep_ret, 0.0)), jnp.sum(done))
            tr = Transition(done, action, value, reward, log_prob, obs)
            return (params, env_state, obs2.reshape(n_envs, -1), jnp.where(done, 0.0, ep_ret), key), (tr, finished)

        def update(carry, _):
            params, opt, env_state, obs, ep_ret, key = carry
            (params, env_state, obs, ep_ret, key), (traj, fin) = jax.lax.scan(
                env_step, (params, env_state, obs, ep_ret, key), None, n_steps)
            _, last_v = network(params, obs)

            def gae(carry, tr):
                g, next_v = carry
                delta = tr.reward + c["gamma"] * next_v * (1 - tr.done) - tr.value
                g = delta + c["gamma"] * c["gae_lambda"] * (1 - tr.done) * g
                return (g, tr.value), g

            _, adv = jax.lax.scan(gae, (jnp.zeros_like(last_v), last_v), traj, reverse=True)
            targets = adv + traj.value

            def epoch(carry, _):
                params, opt, key = carry
                key, k_perm = jax.random.split(key)
                perm = jax.random.permutation(k_perm, batch)
                flat = jax.tree.map(lambda x: x.reshape((batch,) + x.shape[2:])[perm], (traj, adv, targets))
                mbs = jax.tree.map(lambda x: x.reshape((-1, mb) + x.shape[1:]), flat)

                def minibatch(carry, data):
                    params, opt = carry
                    grads = jax.grad(loss_fn)(params, *data)
                    upd, opt = tx.update(grads, opt, params)
                    return (optax.apply_updates(params, upd), opt), None

                (params, opt), _ = jax.lax.scan(minibatch, (params, opt), mbs)
                return (params, opt, key), None

            (params, opt, key), _ = jax.lax.scan(epoch, (params, opt, key), None, int(c["update_epochs"]))
            total, count = jax.tree.map(jnp.sum, fin)
            metric = {"episode_return": jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan),
                      "episodes": count}
            return (params, opt, env_state, obs, ep_ret, key), metric

        (params, *_), metrics = jax.lax.scan(update, (params, opt, env_state, obs, ep_ret, key), None, n_updates)
        return {"params": params, "metrics": metrics}

    return train
