"""BCQ's updates against their equations, and the offline training loop's SB3 semantics."""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_bcq import BCQ
from sb3_bcq.common.utils import _openmp_runtime, denormals_flushed, flush_denormal, set_flush_denormal
from sb3_bcq.common.vae import vae_loss
from tests.conftest import SMALL_NET, copy_rows, fill_random_buffer, make_loss_diverge, vae_terms_by_hand


def make_model(buffer, env="Pendulum-v1", **kwargs) -> BCQ:
    kwargs.setdefault("policy_kwargs", SMALL_NET)
    kwargs.setdefault("seed", 0)
    return BCQ("MlpPolicy", env, replay_buffer=buffer, **kwargs)


def fixed_batch(model: BCQ, size: int = 8) -> ReplayBufferSamples:
    return model._training_data(size).sample(size)


def test_paper_defaults(pendulum_buffer):
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)
    policy = model.policy
    assert (model.learning_rate, model.batch_size, model.gamma, model.tau) == (1e-3, 100, 0.99, 0.005)
    assert model.n_value_samples == 10 and model.value_states == "current"
    assert policy.net_arch == [400, 300] and policy.vae_net_arch == [400, 300]
    assert policy.phi == 0.05 and policy.latent_clip == 0.5 and policy.n_action_samples == 100
    assert policy.latent_dim == 2 * 1 and model.kl_weight == pytest.approx(1 / 2)
    hidden = [m.out_features for m in policy.value.net if isinstance(m, th.nn.Linear)]
    assert hidden == [400, 300, 1]
    assert all(isinstance(opt, th.optim.Adam) for opt in model._optimizers)
    assert all(group["lr"] == 1e-3 for opt in model._optimizers for group in opt.param_groups)


def test_kl_of_standard_normal_is_zero(pendulum_buffer):
    model = make_model(pendulum_buffer)
    obs, actions = th.zeros(4, 3), th.zeros(4, 1)
    zeros = th.zeros(4, model.policy.latent_dim)
    model.vae.encode = lambda o, a: (zeros, zeros)  # μ = 0, log σ = 0
    _, _, kl = model.vae_loss(obs, actions)
    assert kl.item() == pytest.approx(0.0, abs=1e-7)


def test_vae_loss_matches_hand_computation(pendulum_buffer):
    model = make_model(pendulum_buffer)
    data = fixed_batch(model)
    th.manual_seed(3)
    loss, reconstruction_loss, kl = model.vae_loss(data.observations, data.actions)
    th.manual_seed(3)
    # Pendulum's torque lies in [-2, 2]: the default measures the error in env units, as the author's code
    expected_rec, expected_kl = vae_terms_by_hand(model.vae, data.observations, data.actions, max_action=2.0)
    assert reconstruction_loss.item() == pytest.approx(expected_rec.item(), rel=1e-5)
    assert kl.item() == pytest.approx(expected_kl.item(), rel=1e-5)
    assert loss.item() == pytest.approx((expected_rec + expected_kl / model.policy.latent_dim).item(), rel=1e-5)


@pytest.fixture(scope="module")
def hopper_shaped_buffer():
    """Random transitions with 3 action dimensions (Hopper's shapes, J = 6), where dimension scaling shows."""
    return fill_random_buffer("Hopper-v5", 300)


@pytest.mark.parametrize("reconstruction", ["mean", "sum"])
def test_vae_weighting_on_three_action_dimensions(hopper_shaped_buffer, reconstruction):
    model = make_model(hopper_shaped_buffer, env="Hopper-v5", vae_reconstruction=reconstruction)
    assert model.policy.latent_dim == 6 and model.kl_weight == pytest.approx(1 / 6)
    data = fixed_batch(model, 32)
    th.manual_seed(4)
    loss, reconstruction_loss, kl = model.vae_loss(data.observations, data.actions)
    th.manual_seed(4)
    mean_rec, expected_kl = vae_terms_by_hand(model.vae, data.observations, data.actions, "mean")
    th.manual_seed(4)
    sum_rec, _ = vae_terms_by_hand(model.vae, data.observations, data.actions, "sum")
    assert sum_rec.item() == pytest.approx(3 * mean_rec.item(), rel=1e-5)  # 3 action dimensions
    expected_rec = mean_rec if reconstruction == "mean" else sum_rec
    assert reconstruction_loss.item() == pytest.approx(expected_rec.item(), rel=1e-5)
    assert kl.item() == pytest.approx(expected_kl.item(), rel=1e-5)
    assert loss.item() == pytest.approx((expected_rec + expected_kl / 6).item(), rel=1e-5)


def test_the_defaults_are_table_1s_and_sb3s(pendulum_buffer, recwarn):
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)
    assert (model.learning_rate, model.batch_size, model.tau, model.gamma) == (1e-3, 100, 0.005, 0.99)
    assert (model.n_value_samples, model.variant, model.value_states, model.min_q_weight) == (
        10,
        "value",
        "current",
        0.75,
    )
    assert model.verbose == 0 and model._stats_window_size == 100 and model.cuda_graph is False
    # On a CPU, nothing about CUDA graphs is said: the warning is for a model saved with them and loaded here.
    assert not [w for w in recwarn if "cuda_graph" in str(w.message)]


def test_constructor_settings_reach_the_algorithm(pendulum_buffer, tmp_path):
    model = make_model(
        pendulum_buffer, gamma=0.9, stats_window_size=7, tensorboard_log=str(tmp_path), verbose=1, n_value_samples=1
    )
    assert model.gamma == 0.9 and model._stats_window_size == 7 and model.verbose == 1
    assert model.tensorboard_log == str(tmp_path) and model.n_value_samples == 1
    for weight in (0.0, 1.0):  # both ends of the later variant's soft minimum
        assert make_model(pendulum_buffer, variant="clipped_double_q", min_q_weight=weight).min_q_weight == weight


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n_value_samples": 0}, "n_value_samples must be positive, got 0"),
        ({"min_q_weight": -0.01}, "min_q_weight must lie in [0, 1], got -0.01"),
        ({"min_q_weight": 1.01}, "min_q_weight must lie in [0, 1], got 1.01"),
    ],
)
def test_bad_algorithm_settings_are_refused_by_name(kwargs, message, pendulum_buffer):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_model(pendulum_buffer, **kwargs)


def test_vae_weighting_is_validated(pendulum_buffer):
    with pytest.raises(ValueError, match="reconstruction must be one of"):
        make_model(pendulum_buffer, vae_reconstruction="median")
    with pytest.raises(ValueError, match="kl_weight must be non-negative"):
        make_model(pendulum_buffer, kl_weight=-1.0)
    model = make_model(pendulum_buffer, kl_weight=0.0)  # a plain autoencoder's objective is a valid choice
    data = fixed_batch(model)
    with pytest.raises(ValueError, match=r"reconstruction must be one of \('mean', 'sum'\), got 'median'"):
        vae_loss(model.vae, data.observations, data.actions, 0.5, "median")  # type: ignore[arg-type]
    loss, reconstruction_loss, kl = model.vae_loss(data.observations, data.actions)
    assert kl.item() > 0 and loss.item() == reconstruction_loss.item()


def test_critic_target_uses_target_value_and_terminals(pendulum_buffer):
    model = make_model(pendulum_buffer)
    data = fixed_batch(model)
    dones = th.zeros_like(data.dones)
    dones[::2] = 1.0
    data = data._replace(dones=dones)
    loss, q = model.critic_loss(data)
    v_next = model.value_target(data.next_observations)
    target = data.rewards + (1 - dones) * 0.99 * v_next
    assert th.allclose(q, model.critic(data.observations, data.actions)[0])
    assert loss.item() == pytest.approx(F.mse_loss(q, target).item(), rel=1e-5)
    # A terminal transition's target is its reward alone (Eq. 12).
    with th.no_grad():
        model.value_target.net[-1].bias.add_(100.0)
    loss_shifted, _ = model.critic_loss(data)
    target_shifted = data.rewards + (1 - dones) * 0.99 * model.value_target(data.next_observations)
    assert th.equal(target_shifted[::2], data.rewards[::2])
    assert loss_shifted.item() == pytest.approx(F.mse_loss(q, target_shifted).item(), rel=1e-5)


def test_perturbation_bounded_by_phi_and_actions_in_range(pendulum_buffer):
    model = make_model(pendulum_buffer, policy_kwargs={**SMALL_NET, "phi": 0.05})
    with th.no_grad():
        for param in model.actor.parameters():
            param.mul_(50.0)  # drive the tanh into saturation
        obs = th.randn(256, 3) * 5
        actions = th.empty(256, 1).uniform_(-0.9, 0.9)
        perturbed = model.actor(obs, actions)
        decoded = model.vae.decode(obs)
    assert (perturbed - actions).abs().max().item() <= 0.05 + 1e-6
    assert (perturbed - actions).abs().max().item() > 0.04  # saturated: the bound is reached, not just respected
    assert decoded.abs().max().item() <= 1.0


def test_prior_latent_is_clipped(pendulum_buffer):
    model = make_model(pendulum_buffer)
    seen = {}
    handle = model.vae.decoder.register_forward_pre_hook(lambda m, args: seen.update(latent=args[0][:, 3:]))
    model.vae.decode(th.zeros(5000, 3))
    handle.remove()
    assert seen["latent"].abs().max().item() == pytest.approx(0.5)


def test_perturbation_loss_is_eq10(pendulum_buffer):
    model = make_model(pendulum_buffer)
    obs = fixed_batch(model).observations
    th.manual_seed(1)
    loss = model.perturbation_loss(obs)
    th.manual_seed(1)
    sampled = model.vae.decode(obs)
    expected = -model.critic(obs, model.actor(obs, sampled))[0].mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_value_loss_is_eq11(pendulum_buffer):
    model = make_model(pendulum_buffer, n_value_samples=4)
    obs = fixed_batch(model).observations
    th.manual_seed(2)
    loss = model.value_loss(obs)
    th.manual_seed(2)
    targets = []
    states = obs.repeat_interleave(4, dim=0)
    candidates = model.actor(states, model.vae.decode(states))
    q = model.critic(states, candidates)[0].view(-1, 4)
    targets = q.max(dim=1, keepdim=True).values
    expected = F.mse_loss(model.value(obs), targets)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


@pytest.mark.parametrize("value_states", ["current", "next"])
def test_value_states_choose_s_or_next_s(pendulum_buffer, value_states):
    model = make_model(pendulum_buffer, value_states=value_states)
    seen = []
    model.value_loss = lambda obs: seen.append(obs) or th.zeros((), requires_grad=True)
    batches = []
    sample = model._training_data(100).sample

    def record(n):
        batches.append(sample(n))
        return batches[-1]

    model._training_data(100).sample = record
    model.train(1, 100)
    chosen, other = batches[0].observations, batches[0].next_observations
    if value_states == "next":
        chosen, other = other, chosen
    assert th.equal(seen[0], chosen) and not th.equal(seen[0], other)


def test_target_update_rate(pendulum_buffer):
    model = make_model(pendulum_buffer, tau=0.25)
    with th.no_grad():
        for param in model.value.parameters():
            param.add_(1.0)
    before = [p.clone() for p in model.value_target.parameters()]
    model.update_target()
    for old, online, new in zip(before, model.value.parameters(), model.value_target.parameters(), strict=True):
        assert th.allclose(new, 0.25 * online + 0.75 * old)


def test_timeouts_are_not_terminal(pendulum_buffer):
    model = make_model(pendulum_buffer)
    data = model._training_data(1).data
    assert pendulum_buffer.timeouts.sum() == 2 and pendulum_buffer.dones.sum() == 2  # Pendulum only times out
    assert data[:, -1].sum().item() == 0.0


class CountingWrapper(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.steps = self.resets = 0

    def step(self, action):
        self.steps += 1
        return super().step(action)

    def reset(self, **kwargs):
        self.resets += 1
        return super().reset(**kwargs)


def test_learn_leaves_env_and_buffer_untouched(pendulum_buffer):
    env = CountingWrapper(gym.make("Pendulum-v1"))
    before = {name: getattr(pendulum_buffer, name).copy() for name in ("observations", "actions", "rewards", "dones")}
    state = (pendulum_buffer.pos, pendulum_buffer.full)
    model = make_model(pendulum_buffer, env=env)
    model.learn(20)
    assert (env.steps, env.resets) == (0, 0)
    assert model.num_timesteps == 20 and model._n_updates == 20
    for name, values in before.items():
        assert np.array_equal(getattr(pendulum_buffer, name), values), name
    assert (pendulum_buffer.pos, pendulum_buffer.full) == state


def test_callbacks_fire_on_gradient_steps(pendulum_buffer, tmp_path):
    model = make_model(pendulum_buffer)
    calls = []

    class Recorder(BaseCallback):
        def _on_step(self):
            calls.append(self.model.num_timesteps)
            return self.model.num_timesteps < 25  # stop early: learn() must honour it

    eval_cb = EvalCallback(gym.make("Pendulum-v1"), eval_freq=10, n_eval_episodes=1, log_path=str(tmp_path))
    ckpt = CheckpointCallback(save_freq=10, save_path=str(tmp_path / "ckpt"))
    model.learn(40, callback=[Recorder(), eval_cb, ckpt])
    assert calls == list(range(1, 26))
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [10, 20]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["rl_model_10_steps.zip", "rl_model_20_steps.zip"]


@pytest.mark.parametrize("flushed_before", [False, True])
def test_subnormals_are_flushed_inside_learn_and_the_mode_restored_after(pendulum_buffer, flushed_before):
    seen = []

    class Probe(BaseCallback):
        def _on_step(self):
            seen.append(denormals_flushed(every_thread=True))
            if self.model.num_timesteps == 3 and self.model.fail:
                raise RuntimeError("stop")
            return True

    set_flush_denormal(flushed_before)
    try:
        model = make_model(pendulum_buffer)
        model.fail = False
        model.learn(3, callback=Probe())
        assert seen == [True] * 3 and denormals_flushed() == flushed_before
        model.fail = True  # an exception out of learn() restores the mode too
        with pytest.raises(RuntimeError, match="stop"):
            model.learn(3, callback=Probe())
        assert denormals_flushed() == flushed_before
        seen.clear()
        model.fail, model.flush_denormal = False, False  # opted out: the CPU's mode is left as it is
        model.learn(2, callback=Probe())
        assert seen == [flushed_before] * 2
    finally:
        set_flush_denormal(False)


def test_flushing_reaches_every_thread_torch_computes_on():
    """
    The mode is per thread: a product split between two threads must read zero in every row inside the scope (the
    worker thread flushes too, which torch.set_flush_denormal alone leaves it not doing) and not after it.
    """
    if _openmp_runtime() is None:
        pytest.skip("torch's parallel backend here is not OpenMP: only the calling thread can be set")
    threads = th.get_num_threads()
    th.set_num_threads(2)
    try:
        subnormal = th.full((512, 512), 1e-39)
        ones = th.ones(512, 512)
        with flush_denormal():
            assert not th.mm(subnormal, ones).any() and denormals_flushed(every_thread=True)
        assert (th.mm(subnormal, ones) != 0).all() and not denormals_flushed(every_thread=True)
        assert (subnormal * 1.0 != 0).all()
    finally:
        set_flush_denormal(False)
        th.set_num_threads(threads)


def test_progress_bar_and_logger_keys(pendulum_buffer, tmp_path):
    model = make_model(pendulum_buffer)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(10, progress_bar=True, log_interval=5)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("vae_loss", "critic_loss", "actor_loss", "value_loss", "q_mean"):
        assert f"train/{key}" in header
    assert "time/fps" in header


def test_train_from_outside_on_a_growing_buffer(pendulum_buffer):
    growing = ReplayBuffer(200, pendulum_buffer.observation_space, pendulum_buffer.action_space, device="cpu")
    copy_rows(pendulum_buffer, growing, range(50))
    model = make_model(growing, batch_size=16)
    model.train(gradient_steps=3, batch_size=16)  # no learn(), no logger set
    assert model._n_updates == 3 and len(model._training_data(16)) == 50
    # the behavioural agent adds to the buffer: the next train() sees the new rows
    copy_rows(pendulum_buffer, growing, range(50, 120))
    model.train(gradient_steps=2, batch_size=16)
    assert len(model._training_data(16)) == 120
    assert model.logger.name_to_value["train/n_updates"] == 5


def test_predict_is_vectorised_and_in_env_units(pendulum_buffer):
    model = make_model(pendulum_buffer)
    obs = np.stack([model.observation_space.sample() for _ in range(7)])
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (7, 1)
    assert np.all(np.abs(actions) <= 2.0)
    again, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(actions, again)
    single, _ = model.predict(obs[0], deterministic=True)
    assert single.shape == (1,) and np.allclose(single, actions[0], atol=1e-6)
    # Pendulum's bounds are [-2, 2]: the policy's actions in [-1, 1] come out doubled.
    with th.no_grad():
        scaled = model.policy._predict(th.as_tensor(obs), deterministic=True).numpy()
    assert np.allclose(actions, 2.0 * scaled, atol=1e-6) and np.abs(scaled).max() > 1e-3
    # One pass for all states: the critic scores batch × n_action_samples candidates at once.
    seen = []
    handle = model.critic.q_networks[0].register_forward_hook(lambda m, i, o: seen.append(o.shape[0]))
    model.predict(obs, deterministic=False)
    handle.remove()
    assert seen == [7 * 100]
    # Eq. 9 as the paper acts: fresh latents at every call, so two stochastic calls differ (the fixed-latent policy
    # repeats itself); a stochastic call that used the fixed latents gives the deterministic action.
    first, second = (model.predict(obs, deterministic=False)[0] for _ in range(2))
    assert not np.array_equal(first, second) and not np.array_equal(first, actions)


@pytest.mark.parametrize(("data", "env"), [("pendulum_buffer", "Pendulum-v1"), ("hopper_shaped_buffer", "Hopper-v5")])
def test_predict_picks_the_best_scored_candidate(data, env, request):
    """Eq. 9 state by state: each state's own candidates, scored by Q, the best one returned whole (every dimension)."""
    model = make_model(request.getfixturevalue(data), env=env)
    obs = th.as_tensor(np.stack([model.observation_space.sample() for _ in range(3)]), dtype=th.float32)
    latents = model.policy.fixed_latents
    with th.no_grad():
        chosen = model.policy.select_action(obs, latents)
        for i in range(3):
            states = obs[i].expand(len(latents), -1)
            candidates = model.actor(states, model.vae.decode(states, latents))
            best = candidates[model.critic(states, candidates)[0].argmax()]
            assert th.allclose(chosen[i], best, atol=1e-6)
    assert chosen.shape == (3, *model.action_space.shape)


def test_evaluate_policy_on_a_vec_env(pendulum_buffer):
    model = make_model(pendulum_buffer)
    venv = make_vec_env("Pendulum-v1", n_envs=2, seed=1)
    mean, std = evaluate_policy(model, venv, n_eval_episodes=2)
    # Against the episodes by hand: the same policy, the same seeded envs, one deterministic action per step.
    by_hand = []
    for seed in (1, 2):
        env = gym.make("Pendulum-v1")
        obs, _ = env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(model.predict(obs, deterministic=True)[0])
            total, done = total + reward, terminated or truncated
        by_hand.append(total)
    assert mean == pytest.approx(np.mean(by_hand), rel=1e-5) and std == pytest.approx(np.std(by_hand), rel=1e-4)


def _params(model):
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_seeded_runs_are_reproducible(pendulum_buffer):
    first = make_model(pendulum_buffer, seed=7)
    first.learn(15)
    second = make_model(pendulum_buffer, seed=7)
    second.learn(15)
    third = make_model(pendulum_buffer, seed=8)
    third.learn(15)
    a, b, c = _params(first), _params(second), _params(third)
    assert all(th.equal(a[k], b[k]) for k in a)
    assert not all(th.equal(a[k], c[k]) for k in a)


@pytest.mark.parametrize(
    ("variant", "method", "key"),
    [
        ("value", "vae_loss", "vae_loss"),
        ("value", "critic_loss", "critic_loss"),
        ("value", "perturbation_loss", "actor_loss"),
        ("value", "value_loss", "value_loss"),
        ("clipped_double_q", "vae_loss", "vae_loss"),
        ("clipped_double_q", "critic_loss", "critic_loss"),
        ("clipped_double_q", "perturbation_loss", "actor_loss"),
    ],
)
def test_a_non_finite_loss_is_named_by_its_logger_key(variant, method, key, pendulum_buffer):
    model = make_model(pendulum_buffer, variant=variant)
    make_loss_diverge(model, method)
    with pytest.raises(FloatingPointError, match=rf"^BCQ: {key} became non-finite \(nan\) at gradient step 1;"):
        model.learn(3)


def test_non_finite_loss_stops_training_before_the_step(pendulum_buffer):
    pendulum_buffer.rewards[:] = 3e38  # finite, but its square is not
    model = make_model(pendulum_buffer)
    with pytest.raises(FloatingPointError, match=r"critic_loss became non-finite .* at gradient step 1"):
        model.learn(5)
    assert all(th.isfinite(p).all() for p in model.critic.parameters())  # the step was refused, not applied


def test_value_states_validated(pendulum_buffer):
    with pytest.raises(ValueError, match="value_states"):
        make_model(pendulum_buffer, value_states="both")


# --- the later variant: two critics with targets, a target perturbation model, no value network ----------------

DOUBLE_Q_NET = {"net_arch": [32, 32], "vae_net_arch": [48, 48]}


def make_double_q(buffer, **kwargs) -> BCQ:
    kwargs.setdefault("policy_kwargs", DOUBLE_Q_NET)
    return make_model(buffer, variant="clipped_double_q", **kwargs)


def test_later_variant_networks(pendulum_buffer):
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer, variant="clipped_double_q")
    assert model.value is None and model.value_target is None
    assert len(model.critic.q_networks) == 2 and len(model.critic_target.q_networks) == 2
    assert model.actor_target is not None and model.min_q_weight == 0.75
    assert model.policy.vae_net_arch == [750, 750] and model.policy.net_arch == [400, 300]
    assert not any(p.requires_grad for p in model.critic_target.parameters())
    assert all(th.equal(a, b) for a, b in zip(model.actor.parameters(), model.actor_target.parameters(), strict=True))


def test_later_variant_target_by_hand(pendulum_buffer):
    model = make_double_q(pendulum_buffer, n_value_samples=5, min_q_weight=0.6)
    model.learn(20)  # the targets now lag behind the online networks (tau = 0.005), so the two can be told apart
    data = fixed_batch(model, 6)
    th.manual_seed(4)
    value = model.next_state_value(data.next_observations)

    def by_hand(actor, critic):
        th.manual_seed(4)
        states = data.next_observations.repeat_interleave(5, dim=0)
        candidates = actor(states, model.vae.decode(states))
        q1, q2 = critic(states, candidates)
        mixed = 0.6 * th.minimum(q1, q2) + 0.4 * th.maximum(q1, q2)
        return mixed.view(6, 5).max(dim=1, keepdim=True).values

    with th.no_grad():
        expected = by_hand(model.actor_target, model.critic_target)
        online = by_hand(model.actor, model.critic)
    assert th.allclose(value, expected)
    assert (value - online).abs().max() > 1e-4  # read from the targets, not from the online networks
    th.manual_seed(4)
    loss, _q = model.critic_loss(data)
    target = data.rewards + (1 - data.dones) * 0.99 * expected
    q1_now, q2_now = model.critic(data.observations, data.actions)
    assert loss.item() == pytest.approx((F.mse_loss(q1_now, target) + F.mse_loss(q2_now, target)).item(), rel=1e-5)


def test_later_variant_trains_updates_both_targets_and_round_trips(pendulum_buffer, tmp_path):
    model = make_double_q(pendulum_buffer, tau=0.5)
    critic_target_before = [p.clone() for p in model.critic_target.parameters()]
    actor_target_before = [p.clone() for p in model.actor_target.parameters()]
    model.learn(5)
    assert not all(th.equal(a, b) for a, b in zip(critic_target_before, model.critic_target.parameters(), strict=True))
    assert not all(th.equal(a, b) for a, b in zip(actor_target_before, model.actor_target.parameters(), strict=True))
    assert "train/value_loss" not in model.logger.name_to_value
    model.save(tmp_path / "later.zip")
    loaded = BCQ.load(tmp_path / "later.zip")
    assert loaded.variant == "clipped_double_q" and loaded.value is None
    a, b = _params(model), _params(loaded)
    assert set(a) == set(b) and all(th.equal(a[k], b[k]) for k in a)
    obs = np.stack([model.observation_space.sample() for _ in range(4)])
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


def test_variant_validated(pendulum_buffer):
    with pytest.raises(ValueError, match="variant must be one of"):
        make_model(pendulum_buffer, variant="td3")
    with pytest.raises(ValueError, match="contradicts"):
        make_model(pendulum_buffer, variant="value", policy_kwargs={"variant": "clipped_double_q"})


def test_perturbation_update_trains_only_phi(pendulum_buffer):
    model = make_model(pendulum_buffer)
    loss = model.perturbation_loss(fixed_batch(model).observations)
    loss.backward()
    assert all(p.grad is None for p in model.critic.parameters())
    assert all(p.grad is not None for p in model.actor.parameters())
    assert all(p.requires_grad for p in model.critic.parameters())  # restored for the critic's own update


@pytest.mark.parametrize("variant", ["value", "clipped_double_q"])
def test_fast_path_matches_plain_path(pendulum_buffer, variant):
    """Fused Adam and the frozen-critic perturbation update change the speed, not the numbers."""
    fast = make_model(pendulum_buffer, variant=variant, policy_kwargs=DOUBLE_Q_NET)
    plain = make_model(pendulum_buffer, variant=variant, policy_kwargs={**DOUBLE_Q_NET, "optimizer_kwargs": {}})
    assert fast.critic.optimizer.defaults["fused"] and not plain.critic.optimizer.defaults.get("fused")
    plain.policy.load_state_dict(fast.policy.state_dict())

    def plain_perturbation_loss(obs):  # Eq. 10 without freezing the critic
        features = plain.policy.features(obs)
        with th.no_grad():
            sampled = plain.vae.decode(features)
        return -plain.policy.q_value(obs, plain.actor(features, sampled)).mean()

    plain.perturbation_loss = plain_perturbation_loss
    for model in (fast, plain):
        th.manual_seed(11)  # same seed, same sampler seed: the same mini-batches and latent draws for both
        model.train(gradient_steps=5, batch_size=32)
    for (name, a), b in zip(fast.policy.state_dict().items(), plain.policy.state_dict().values(), strict=True):
        assert th.allclose(a, b, rtol=1e-4, atol=1e-6), name
    for key in ("train/critic_loss", "train/actor_loss", "train/vae_loss"):
        assert fast.logger.name_to_value[key] == pytest.approx(plain.logger.name_to_value[key], rel=1e-4)


# --- Deferred non-finite checks and CUDA graphs (the GPU path) -----------------------------------------------------


def _optimizer_states(model):
    return [opt.state_dict()["state"] for opt in model._optimizers]


@pytest.mark.parametrize("variant", ["value", "clipped_double_q"])
def test_deferred_checks_change_nothing(pendulum_buffer, tmp_path, variant):
    """The device-side check (the GPU default) trains the same model and logs the same losses as the host check."""
    models = [make_model(pendulum_buffer, variant=variant, policy_kwargs=DOUBLE_Q_NET) for _ in range(2)]
    assert models[0]._guard is None  # on a CPU the check is immediate
    models[1]._use_deferred_checks(models[1]._optimizers)
    for model, name in zip(models, ("immediate", "deferred"), strict=True):
        model.set_logger(configure(str(tmp_path / name), ["csv"]))
        th.manual_seed(11)  # the same latent draws for both (the sampler has its own seeded generator)
        model.learn(12, log_interval=5)
    assert models[1]._pending_losses == []  # read at the last dump and at the end of learn()
    a, b = _params(models[0]), _params(models[1])
    assert all(th.allclose(a[k], b[k], atol=1e-6) for k in a)
    logs = [(tmp_path / name / "progress.csv").read_text().splitlines() for name in ("immediate", "deferred")]
    assert len(logs[0]) == len(logs[1]) == 4  # header and three dumps: steps 5 and 10, and the end of learn()
    header = logs[0][0].split(",")
    for row_a, row_b in zip(logs[0][1:], logs[1][1:], strict=True):
        for key, x, y in zip(header, row_a.split(","), row_b.split(","), strict=True):
            if key.startswith("train/"):
                assert float(x) == pytest.approx(float(y), rel=1e-5, abs=1e-7), key


def test_deferred_check_stops_at_the_same_model(pendulum_buffer):
    """A non-finite loss found late leaves exactly the model the immediate check stops at: nothing after it applied."""
    immediate, deferred = make_model(pendulum_buffer), make_model(pendulum_buffer)
    deferred._use_deferred_checks(deferred._optimizers)
    for model in (immediate, deferred):
        th.manual_seed(11)
        model.learn(4)  # targets and networks apart, so that a target update after the failure would show
        data = model._dataset
        data.data[:, 2 * data.obs_dim + data.action_dim] = 3e38  # finite rewards, but the critic's error is not
        with pytest.raises(FloatingPointError, match=r"critic_loss became non-finite .* at gradient step 5"):
            model.learn(6, reset_num_timesteps=False)
    # The VAE's fifth step applied, nothing after it (a guarded target update rounds apart from SB3's).
    a, b = _params(immediate), _params(deferred)
    assert all(th.allclose(a[k], b[k], rtol=1e-5, atol=1e-7) for k in a)
    for state_a, state_b in zip(_optimizer_states(immediate), _optimizer_states(deferred), strict=True):
        for key in state_a:
            assert all(th.allclose(state_a[key][k], state_b[key][k], rtol=1e-5, atol=1e-7) for k in state_a[key])
    assert deferred._guard.item() == 0.0  # reset: a later learn() starts from this finite model


def test_deferred_checks_need_fused_optimizers(pendulum_buffer):
    model = make_model(pendulum_buffer, policy_kwargs={**SMALL_NET, "optimizer_kwargs": {}})
    with pytest.raises(ValueError, match="fused"):
        model._use_deferred_checks(model._optimizers)


def test_cuda_graph_needs_cuda(pendulum_buffer):
    if th.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ValueError, match="cuda_graph=True needs a CUDA device"):
        make_model(pendulum_buffer, cuda_graph=True, device="cpu")


needs_cuda = pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA device")


@needs_cuda
@pytest.mark.parametrize("variant", ["value", "clipped_double_q"])
def test_cuda_graph_trains_like_the_eager_step(pendulum_buffer, variant):
    """Captured and eager steps draw the same mini-batches; their losses follow the same course."""
    graph = make_model(pendulum_buffer, variant=variant, policy_kwargs=DOUBLE_Q_NET, device="cuda", cuda_graph=True)
    eager = make_model(pendulum_buffer, variant=variant, policy_kwargs=DOUBLE_Q_NET, device="cuda")
    assert eager._guard is not None  # CUDA checks on the device by default
    eager.policy.load_state_dict(graph.policy.state_dict())
    for model in (graph, eager):
        model.learn(300)
    assert graph._captured is not None and graph._captured.graph is not None
    for key in ("train/critic_loss", "train/vae_loss", "train/actor_loss"):
        assert np.isfinite(graph.logger.name_to_value[key])
        assert graph.logger.name_to_value[key] == pytest.approx(eager.logger.name_to_value[key], rel=0.5, abs=0.05)
    assert all(th.isfinite(p).all() for p in graph.policy.parameters())


@needs_cuda
def test_cuda_graph_refuses_a_non_finite_loss(pendulum_buffer):
    pendulum_buffer.rewards[:] = 3e38
    model = make_model(pendulum_buffer, device="cuda", cuda_graph=True)
    with pytest.raises(FloatingPointError, match=r"critic_loss became non-finite .* at gradient step 1"):
        model.learn(8)  # past the warm-up steps, into the captured ones
    assert all(th.isfinite(p).all() for p in model.critic.parameters())


@needs_cuda
def test_cuda_graph_dropped_when_the_buffer_grows(pendulum_buffer):
    buffer = ReplayBuffer(2000, pendulum_buffer.observation_space, pendulum_buffer.action_space)
    copy_rows(pendulum_buffer, buffer, range(500))
    model = make_model(buffer, device="cuda", cuda_graph=True)
    model.train(gradient_steps=6, batch_size=32)
    copy_rows(pendulum_buffer, buffer, range(500, 1000))
    with pytest.warns(UserWarning, match="without the graph"):
        model.train(gradient_steps=2, batch_size=32)
    assert not model.cuda_graph
