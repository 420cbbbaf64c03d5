#!/usr/bin/env python3
"""PyTorch reference for the `epoch` shapes of `cargo bench -p uspc-core --bench update_step`.

One on-policy epoch update at point-goal's sizes, written as OmniSafe 0.5 computes it
(`PolicyGradient._update` with PPO-Lag's clipped loss; `CPO._update_actor` with its
double-backward Fisher-vector product, 15 CG iterations and the backtracking line search, then
`NaturalPG._update`'s critic passes), on random epochs of 1000 and 20000 transitions in paths
of 500 steps: the same work the Rust bench times. PPO-Lag runs all 40 passes (no KL early
stop). Prints ms/epoch, the median of 10 (1000) or 3 (20000) repetitions.

    python scripts/bench/onpolicy_torch.py [--threads 2] [--obs 12]

The observation width defaults to the built-in point-goal task's (the Rust bench prints it).
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    def __init__(self, obs: int, act: int) -> None:
        super().__init__()
        self.mean = mlp([obs, 64, 64, act])
        self.log_std = nn.Parameter(torch.zeros(act))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean(obs), torch.exp(self.log_std))


def flat_params(m: nn.Module) -> torch.Tensor:
    return torch.cat([p.data.view(-1) for p in m.parameters()])


def set_params(m: nn.Module, flat: torch.Tensor) -> None:
    i = 0
    for p in m.parameters():
        n = p.numel()
        p.data.copy_(flat[i : i + n].view_as(p))
        i += n


def flat_grad(m: nn.Module) -> torch.Tensor:
    return torch.cat([p.grad.view(-1) for p in m.parameters()])


def gae(rew, val, last_val, ends, gamma=0.99, lam=0.95):
    adv = torch.zeros_like(rew)
    n = rew.shape[0]
    start = 0
    for end in ends:
        v = torch.cat([val[start:end], last_val[start : start + 1]])  # bootstrap value
        deltas = rew[start:end] + gamma * v[1:] - v[:-1]
        running = 0.0
        for i in range(end - start - 1, -1, -1):
            running = deltas[i] + gamma * lam * running
            adv[start + i] = running
        start = end
    assert start == n
    return adv, adv + val


def critic_step(critic, opt, obs, target):
    opt.zero_grad()
    loss = nn.functional.mse_loss(critic(obs).squeeze(-1), target)
    for p in critic.parameters():
        loss = loss + p.pow(2).sum() * 0.001
    loss.backward()
    nn.utils.clip_grad_norm_(critic.parameters(), 40.0)
    opt.step()


def prepare(epoch, actor, vr, vc):
    obs, act, rew, cost, last_obs, ends = epoch
    with torch.no_grad():
        adv_r, tr = gae(rew, vr(obs).squeeze(-1), vr(last_obs).squeeze(-1), ends)
        adv_c, tc = gae(cost, vc(obs).squeeze(-1), vc(last_obs).squeeze(-1), ends)
        adv_r = (adv_r - adv_r.mean()) / (adv_r.std(unbiased=False) + 1e-8)
        adv_c = adv_c - adv_c.mean()
        logp = actor.dist(obs).log_prob(act).sum(-1)
    return obs, act, logp, adv_r, adv_c, tr, tc


def ppo_lag_epoch(epoch, nets, lam=0.001):
    actor, vr, vc, a_opt, r_opt, c_opt = nets
    obs, act, logp, adv_r, adv_c, tr, tc = prepare(epoch, actor, vr, vc)
    adv = (adv_r - lam * adv_c) / (1 + lam)
    n = obs.shape[0]
    with torch.no_grad():
        old = actor.dist(obs)
    for _ in range(40):
        for idx in torch.randperm(n).split(64):
            critic_step(vr, r_opt, obs[idx], tr[idx])
            critic_step(vc, c_opt, obs[idx], tc[idx])
            a_opt.zero_grad()
            ratio = torch.exp(actor.dist(obs[idx]).log_prob(act[idx]).sum(-1) - logp[idx])
            clipped = torch.clamp(ratio, 0.8, 1.2)
            loss = -torch.min(ratio * adv[idx], clipped * adv[idx]).mean()
            loss.backward()
            nn.utils.clip_grad_norm_(actor.parameters(), 40.0)
            a_opt.step()
        with torch.no_grad():
            torch.distributions.kl.kl_divergence(old, actor.dist(obs)).sum(-1).mean().item()


def cg(fvp, b, iters=15, tol=1e-10, eps=1e-6):
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r.dot(r)
    for _ in range(iters):
        z = fvp(p)
        alpha = rr / (p.dot(z) + eps)
        x += alpha * p
        r -= alpha * z
        new = r.dot(r)
        if torch.sqrt(new) < tol:
            break
        p = r + new / (rr + eps) * p
        rr = new
    return x


def cpo_epoch(epoch, nets, target_kl=0.01, violation=5.0):
    actor, vr, vc, _a_opt, r_opt, c_opt = nets
    obs, act, logp, adv_r, adv_c, tr, tc = prepare(epoch, actor, vr, vc)

    def fvp(v):
        actor.zero_grad()
        q = actor.dist(obs)
        with torch.no_grad():
            p = actor.dist(obs)
        kl = torch.distributions.kl.kl_divergence(p, q).mean()
        g = torch.autograd.grad(kl, tuple(actor.parameters()), create_graph=True)
        g = torch.cat([x.view(-1) for x in g])
        hv = torch.autograd.grad((g * v).sum(), tuple(actor.parameters()))
        return torch.cat([x.contiguous().view(-1) for x in hv]) + 0.1 * v

    def losses():
        ratio = torch.exp(actor.dist(obs).log_prob(act).sum(-1) - logp)
        return -(ratio * adv_r).mean(), (ratio * adv_c).mean()

    theta = flat_params(actor)
    actor.zero_grad()
    lr, _ = losses()
    lr.backward()
    g = -flat_grad(actor)
    x = cg(fvp, g)
    q = x.dot(fvp(x))
    actor.zero_grad()
    _, lc = losses()
    lc.backward()
    b = flat_grad(actor)
    p = cg(fvp, b)
    r, s = g.dot(p), b.dot(p)
    c = torch.tensor(violation)
    # Case 1 (c >= 0, B >= 0) or case 0: the common violating case of an early epoch.
    big_a, big_b = q - r**2 / (s + 1e-8), 2 * target_kl - c**2 / (s + 1e-8)
    if big_b >= 0:
        lam = torch.sqrt(big_a.clamp(min=0) / big_b)
        nu = torch.clamp(lam * c + r, min=0) / (s + 1e-8)
        step = (x - nu * p) / (lam + 1e-8)
    else:
        step = -torch.sqrt(2 * target_kl / (s + 1e-8)) * p
    with torch.no_grad():
        old = actor.dist(obs)
        before_r, before_c = losses()
        frac = 1.0
        for _ in range(20):
            set_params(actor, theta + frac * step)
            after_r, after_c = losses()
            kl = torch.distributions.kl.kl_divergence(old, actor.dist(obs)).mean()
            if after_c - before_c <= max(-violation, 0) and kl <= target_kl:
                break
            frac *= 0.8
        else:
            frac = 0.0
        set_params(actor, theta + frac * step)
    n = obs.shape[0]
    for _ in range(10):
        for idx in torch.randperm(n).split(128):
            critic_step(vr, r_opt, obs[idx], tr[idx])
            critic_step(vc, c_opt, obs[idx], tc[idx])


def random_epoch(n: int, obs_dim: int, act_dim: int):
    """Uniform observations, actions and rewards in [-1, 1], costs Bernoulli(0.1), paths of
    500 steps; `gae` reads path k's bootstrap value at its first index, so the paths' last
    observations are laid out there."""
    g = torch.Generator().manual_seed(1)
    u = lambda *s: torch.rand(*s, generator=g) * 2 - 1  # noqa: E731
    ends = list(range(500, n, 500)) + [n]
    laid = torch.zeros(n, obs_dim)
    for start in [0] + ends[:-1]:
        laid[start] = u(obs_dim)
    cost = (torch.rand(n, generator=g) < 0.1).float()
    return u(n, obs_dim), u(n, act_dim), u(n), cost, laid, ends


def nets(obs: int, act: int):
    actor, vr, vc = Actor(obs, act), mlp([obs, 64, 64, 1]), mlp([obs, 64, 64, 1])
    return (
        actor,
        vr,
        vc,
        torch.optim.Adam(actor.parameters(), lr=3e-4),
        torch.optim.Adam(vr.parameters(), lr=1e-3),
        torch.optim.Adam(vc.parameters(), lr=1e-3),
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--obs", type=int, default=12)
    ap.add_argument("--act", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    for n in (1000, 20000):
        for name, fn in (("ppo-lag", ppo_lag_epoch), ("cpo", cpo_epoch)):
            ns = nets(args.obs, args.act)
            epoch = random_epoch(n, args.obs, args.act)
            reps = 3 if n > 5000 else 10
            times = []
            for _ in range(reps):
                t = time.perf_counter()
                fn(epoch, ns)
                times.append(time.perf_counter() - t)
            times.sort()
            print(f"{name:<12} epoch {n:>5} transitions (obs{args.obs}, act{args.act}, 64x64 tanh) "
                  f"{1e3 * times[reps // 2]:>9.1f} ms/epoch (median of {reps})")


if __name__ == "__main__":
    main()
