"""Issue 32, lever 1: the whole iteration of Algorithm 1 as one compiled graph, against the eager step.

The library's step runs each loss, backward pass and optimizer call as separate eager calls; ``torch.compile`` of
that method breaks its graph at every finiteness check and optimizer call, and the pieces cannot be backwarded
through (measured on 2026-12-22: "Trying to backward through the graph a second time"). This probe writes the same
iteration as one pure function of the four networks' parameters and Adam states (``torch.func.grad`` for the three
gradient computations, Adam's update written out, the target's Polyak step), so that ``torch.compile(fullgraph=True)``
captures forward passes, backward passes and optimizer steps as one graph and Inductor fuses the elementwise work
between the products.

The probe reads the networks of a library ``BCQ`` (the default configuration: Algorithm 1, 400-300, n = 10, flat
observations) and trains copies of them. The noise of the three VAE draws is drawn outside the graph, in the
library's order, so that ``--check`` can compare both steps on the same batches and noise.

    python benchmarks/compiled_step.py --check             # largest parameter difference over 200 iterations
    python benchmarks/compiled_step.py --author-code ../BCQ --threads 1 --rounds 3 --steps 300

Timings are interleaved rounds of the library's ``train``, the compiled step and the author's early code
(sfujim/BCQ at 115f77d) on the same Hopper-v5 dataset as ``bench_training.py``; the ratios are per round.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import torch as th
from torch.func import functional_call, grad

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from bench_training import author_trainer, make_dataset

Params = dict[str, th.Tensor]


def params_of(module: th.nn.Module) -> Params:
    return {name: p.detach().clone() for name, p in module.named_parameters()}


def sub(params: Params, prefix: str) -> Params:
    """The parameters of a submodule, renamed as the submodule names them."""
    return {name[len(prefix) + 1 :]: p for name, p in params.items() if name.startswith(prefix + ".")}


class FunctionalBCQ:
    """Algorithm 1's iteration as a pure function of the networks' parameters, built from a library BCQ."""

    def __init__(self, model: Any) -> None:
        self.vae, self.actor, self.critic, self.value = model.vae, model.actor, model.critic, model.value
        self.gamma, self.tau, self.n = model.gamma, model.tau, model.n_value_samples
        self.kl_weight, self.latent_clip = model.kl_weight, model.vae.latent_clip
        self.log_std_bounds = model.vae.log_std_bounds
        self.weights = 1.0 if model._reconstruction_weights is None else model._reconstruction_weights
        self.lr = model.lr_schedule(1.0)
        self.state = {
            "vae": params_of(model.vae),
            "critic": params_of(model.critic),
            "actor": params_of(model.actor),
            "value": params_of(model.value),
            "value_target": params_of(model.value_target),
        }
        # Adam's first and second moments per trained network
        self.moments = {name: (self.zeros(name), self.zeros(name)) for name in ("vae", "critic", "actor", "value")}
        self.t = th.zeros(())

    def zeros(self, name: str) -> Params:
        return {k: th.zeros_like(v) for k, v in self.state[name].items()}

    # -- the networks, functionally -------------------------------------------------------------------------------
    def decode(self, p: Params, obs: th.Tensor, latent: th.Tensor) -> th.Tensor:
        return functional_call(self.vae.decoder, sub(p, "decoder"), (th.cat([obs, latent], dim=1),))

    def q(self, p: Params, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return functional_call(self.critic.qf0, sub(p, "qf0"), (th.cat([obs, actions], dim=1),))

    def perturb(self, p: Params, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        xi = functional_call(self.actor.net, sub(p, "net"), (th.cat([obs, actions], dim=1),))
        return (actions + self.actor.phi * xi).clamp(-1.0, 1.0)

    def v(self, p: Params, obs: th.Tensor) -> th.Tensor:
        return functional_call(self.value.net, sub(p, "net"), (obs,))

    # -- the losses (the same equations as BCQ's methods) ---------------------------------------------------------
    def vae_and_critic_loss(self, vae_p, critic_p, target_p, obs, actions, rewards, next_obs, dones, noise):
        hidden = functional_call(self.vae.encoder, sub(vae_p, "encoder"), (th.cat([obs, actions], dim=1),))
        mean = functional_call(self.vae.mean, sub(vae_p, "mean"), (hidden,))
        log_std = functional_call(self.vae.log_std, sub(vae_p, "log_std"), (hidden,)).clamp(*self.log_std_bounds)
        decoded = self.decode(vae_p, obs, mean + log_std.exp() * noise)
        reconstruction = ((decoded - actions).pow(2) * self.weights).mean(dim=1).mean()
        kl = -0.5 * (1 + 2 * log_std - mean.pow(2) - (2 * log_std).exp()).sum(dim=1).mean()
        target = rewards + (1.0 - dones) * self.gamma * self.v(target_p, next_obs)
        critic_loss = (self.q(critic_p, obs, actions) - target.detach()).pow(2).mean()
        return reconstruction + self.kl_weight * kl + critic_loss

    def perturbation_loss(self, actor_p, vae_p, critic_p, obs, noise):
        sampled = self.decode(vae_p, obs, noise.clamp(-self.latent_clip, self.latent_clip)).detach()
        return -self.q(critic_p, obs, self.perturb(actor_p, obs, sampled)).mean()

    def value_loss(self, value_p, vae_p, actor_p, critic_p, obs, noise):
        states = obs.repeat_interleave(self.n, dim=0)
        sampled = self.decode(vae_p, states, noise.clamp(-self.latent_clip, self.latent_clip))
        candidates = self.perturb(actor_p, states, sampled)
        target = self.q(critic_p, states, candidates).view(obs.shape[0], self.n).max(dim=1, keepdim=True).values
        return (self.v(value_p, obs) - target.detach()).pow(2).mean()

    # -- the iteration -----------------------------------------------------------------------------------------------
    def adam(self, p: Params, g: Params, m: Params, s: Params, t: th.Tensor) -> tuple[Params, Params, Params]:
        """torch's Adam (betas 0.9, 0.999, eps 1e-8, no weight decay), written out."""
        new_p, new_m, new_s = {}, {}, {}
        c1, c2 = 1 - 0.9**t, 1 - 0.999**t
        for k in p:
            new_m[k] = m[k].lerp(g[k], 0.1)
            new_s[k] = s[k] * 0.999 + 0.001 * g[k] * g[k]
            new_p[k] = p[k] - (self.lr / c1) * new_m[k] / (new_s[k].sqrt() / c2.sqrt() + 1e-8)
        return new_p, new_m, new_s

    def step(self, state, adam, t, obs, actions, rewards, next_obs, dones, noise_vae, noise_pi, noise_v):
        t = t + 1
        g_vae, g_critic = grad(self.vae_and_critic_loss, argnums=(0, 1))(
            state["vae"], state["critic"], state["value_target"], obs, actions, rewards, next_obs, dones, noise_vae
        )
        new, new_adam = dict(state), dict(adam)
        for name, g in (("vae", g_vae), ("critic", g_critic)):
            new[name], *moments = self.adam(state[name], g, *adam[name], t)
            new_adam[name] = tuple(moments)
        g_actor = grad(self.perturbation_loss)(new["actor"], new["vae"], new["critic"], obs, noise_pi)
        new["actor"], *moments = self.adam(state["actor"], g_actor, *adam["actor"], t)
        new_adam["actor"] = tuple(moments)
        g_value = grad(self.value_loss)(new["value"], new["vae"], new["actor"], new["critic"], obs, noise_v)
        new["value"], *moments = self.adam(state["value"], g_value, *adam["value"], t)
        new_adam["value"] = tuple(moments)
        new["value_target"] = {k: v.lerp(new["value"][k], self.tau) for k, v in state["value_target"].items()}
        return new, new_adam, t

    def runner(self, compiled: bool, mode: str | None = None) -> Callable[[Any, int], None]:
        step = th.compile(self.step, fullgraph=True, dynamic=False, mode=mode) if compiled else self.step
        n, latent = self.n, self.vae.latent_dim

        def run(data: Any, batch: int) -> None:
            # The library's order of the VAE's draws: reparametrisation, Eq. 10's candidates, Eq. 11's candidates.
            noises = th.randn(batch, latent), th.randn(batch, latent), th.randn(batch * n, latent)
            self.state, self.moments, self.t = step(
                self.state,
                self.moments,
                self.t,
                data.observations,
                data.actions,
                data.rewards,
                data.next_observations,
                data.dones,
                *noises,
            )

        return run


def check(model: Any, iterations: int, compiled: bool = True, reference: str = "library") -> None:
    """
    Two steps from the same parameters, batches and noise; the largest parameter difference at the end.

    :param reference: ``"library"`` (BCQ's own eager step) or ``"functional"`` (this probe's step, uncompiled)
    """
    functional = FunctionalBCQ(model)
    step = functional.runner(compiled=compiled)
    twin = FunctionalBCQ(model)
    twin_step = twin.runner(compiled=False)
    dataset = model._training_data(100)
    model.policy.set_training_mode(True)
    for i in range(iterations):
        data = dataset.sample(100)
        th.manual_seed(i)
        if reference == "library":
            model._train_step(data)
        else:
            twin_step(data, 100)
        th.manual_seed(i)
        step(data, 100)
    if reference == "functional":
        for name, params in twin.state.items():
            with th.no_grad():
                for k, p in getattr(model, name).named_parameters():
                    p.copy_(params[k])
    worst = 0.0
    for name in functional.state:
        ours = dict(getattr(model, name).named_parameters())
        for k, p in functional.state[name].items():
            difference = (p - ours[k].detach()).abs().max().item()
            if difference > 1e-6:
                print(f"  {name}.{k}: {difference:.3g}")
            worst = max(worst, difference)
    kind = "compiled" if compiled else "eager"
    print(f"{kind} against {reference}: largest parameter difference after {iterations} iterations: {worst:.3g}")


def check_threads(model: Any, twin: Any, iterations: int) -> None:
    """The library's step against itself at 1 and 2 threads: the rounding the thread count alone changes."""
    dataset = model._training_data(100)
    for m in (model, twin):
        m.policy.set_training_mode(True)
    for i in range(iterations):
        data = dataset.sample(100)
        for threads, m in ((1, model), (2, twin)):
            th.set_num_threads(threads)
            th.manual_seed(i)
            m._train_step(data)
    pairs = zip(model.policy.parameters(), twin.policy.parameters(), strict=True)
    worst = max((a - b).abs().max().item() for a, b in pairs)
    print(f"library at 1 against 2 threads: largest parameter difference after {iterations} iterations: {worst:.3g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    parser.add_argument("--iterations", type=int, default=200, help="--check's iterations")
    parser.add_argument("--eager", action="store_true", help="--check the functional step uncompiled")
    parser.add_argument("--reference", choices=["library", "functional", "threads"], default="library")
    parser.add_argument("--mode", default=None, help="torch.compile's mode (default: its default)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--author-code", default=None)
    parser.add_argument("--cache", default="benchmarks/.cache")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    from sb3_bcq import BCQ
    from sb3_bcq.common.utils import flush_denormal

    dataset_path = pathlib.Path(args.cache) / "hopper-random-100000.npz"
    if not dataset_path.is_file():
        dataset_path.parent.mkdir(parents=True, exist_ok=True)
        make_dataset(dataset_path, 100_000)
    model = BCQ("MlpPolicy", None, replay_buffer=dataset_path, device="cpu", seed=0)
    model._ensure_logger()
    if args.check and args.reference == "threads":
        twin = BCQ("MlpPolicy", None, replay_buffer=dataset_path, device="cpu", seed=0)
        twin._ensure_logger()
        check_threads(model, twin, args.iterations)
        return
    if args.check:
        check(model, args.iterations, compiled=not args.eager, reference=args.reference)
        return
    functional = FunctionalBCQ(model)
    compiled = functional.runner(compiled=True, mode=args.mode)
    data = model._training_data(100)
    trainers: dict[str, Callable[[int], None]] = {
        "eager (library)": lambda k: model.train(k, batch_size=100),
        "compiled step": lambda k: [compiled(data.sample(100), 100) for _ in range(k)] and None,
    }
    if args.author_code:
        trainers["author (115f77d)"] = author_trainer(dataset_path, pathlib.Path(args.author_code))
    rates: dict[str, list[float]] = {name: [] for name in trainers}
    with flush_denormal(True):
        for name, train in trainers.items():
            start = time.perf_counter()
            train(30)
            print(f"{name}: warm-up {time.perf_counter() - start:.1f} s", flush=True)
        for _ in range(args.rounds):
            for name, train in trainers.items():
                start = time.perf_counter()
                train(args.steps)
                rates[name].append(args.steps / (time.perf_counter() - start))
    for name, values in rates.items():
        print(f"{name}: {' '.join(f'{r:.1f}' for r in values)} steps/s")
    for name in list(rates)[1:]:
        ratios = [a / b for a, b in zip(rates[name], rates["eager (library)"], strict=True)]
        print(f"{name} / eager: median {statistics.median(ratios):.2f} ({' '.join(f'{r:.2f}' for r in ratios)})")


if __name__ == "__main__":
    main()
