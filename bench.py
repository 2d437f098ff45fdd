"""Benchmarks: the update's throughput against a plain reference, a profile of it, evaluation's speed, every
method's speed and a run's memory.

    python bench.py --throughput                           # updates/s of carl.py's update vs a plain one
    python bench.py --profile                              # where 50 CARL updates at batch 512 spend their time
    python bench.py --profile --methods CDT --batches 256  # the same for another method of sweep.py's
    python bench.py --eval-speed --tasks PointGoal2        # evaluation's share of a run, 1 process vs workers
    python bench.py --method-speed --threads 1             # updates/s of each method, and hours per run
    python bench.py --memory --tasks CarRun AntCircle      # peak memory of a run, small and DSRL-sized data
    python bench.py --pins --threads 1 --batches 512       # what the CPU pins (reproducible.py) cost, in ratios
    python bench.py --verdict --tasks CarRun AntCircle     # the offline verdict's cost beside a run's training

Run them on a quiet machine (no sweep or build beside them), and compare ratios measured in one run: the
machines differ (docs/throughput.md). Sweeps and their reports are sweep.py's.
"""
from __future__ import annotations

import reproducible  # noqa: F401  first: pins numpy's and torch's CPU code paths before they load
import argparse
import copy
import os
import sys
import time
from pathlib import Path

import numpy as np

import carl
import offline_world as world


# ---------------------------------------------------------------------------------------------- throughput
def reference_mlp(cfg: carl.Config, n_in: int, n_out: int, tanh: bool = False, layer_norm: bool = False):
    import torch.nn as nn

    norm = nn.LayerNorm if layer_norm else (lambda width: nn.Identity())
    layers = [nn.Linear(n_in, cfg.hidden), norm(cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.hidden),
              norm(cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, n_out)]
    return nn.Sequential(*layers, *([nn.Tanh()] if tanh else [])).to(cfg.device)


def reference_soft_update(target, online, tau: float) -> None:
    for t, o in zip(target.parameters(), online.parameters()):
        t.data.copy_((1 - tau) * t.data + tau * o.data)


def reference_relabel_fn(cfg: carl.Config, obs_dim: int, act_dim: int, penalty: float, threshold: float,
                         cost_q_max: float):
    """CARL's own part of the update written the straightforward way: the FQE step on a cost critic with
    nn.LayerNorm, default Adam and a per-parameter target loop, then the Eq. 5 relabel with a second Q_c forward.
    Returns relabel(batch, policy) -> the relabeled rewards."""
    import torch
    import torch.nn.functional as F

    qc = reference_mlp(cfg, obs_dim + act_dim, 1, layer_norm=cfg.cost_layer_norm)
    qc_target = copy.deepcopy(qc)
    cost_opt = torch.optim.Adam(qc.parameters(), lr=cfg.lr)

    def relabel(b, policy):
        sa = torch.cat([b["obs"], b["actions"]], -1)
        with torch.no_grad():
            next_a = policy(b["next_obs"])
            next_qc = qc_target(torch.cat([b["next_obs"], next_a], -1))[:, 0]
            target_c = b["costs"] + cfg.gamma * (1 - b["dones"]) * next_qc
            if cfg.fqe_bound:
                target_c = target_c.clamp(0, cost_q_max)
        cost_loss = F.mse_loss(qc(sa)[:, 0], target_c)
        cost_opt.zero_grad()
        cost_loss.backward()
        cost_opt.step()
        reference_soft_update(qc_target, qc, cfg.tau)
        with torch.no_grad():
            unsafe = qc(sa)[:, 0] > threshold
            return torch.where(unsafe, torch.full_like(b["rewards"], -penalty), b["rewards"])

    return relabel


def reference_td3bc_update_fn(cfg: carl.Config, obs_dim: int, act_dim: int, relabel):
    """CARL on TD3-BC written the straightforward way: separate twin critics, default Adam, a per-parameter
    target update loop. Used only as the throughput reference."""
    import torch
    import torch.nn.functional as F

    actor, q1, q2 = (reference_mlp(cfg, obs_dim, act_dim, tanh=True), reference_mlp(cfg, obs_dim + act_dim, 1),
                     reference_mlp(cfg, obs_dim + act_dim, 1))
    targets = {name: copy.deepcopy(net) for name, net in (("actor", actor), ("q1", q1), ("q2", q2))}
    actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    critic_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=cfg.lr)
    step = [0]

    def update(b):
        rewards = relabel(b, actor)
        sa = torch.cat([b["obs"], b["actions"]], -1)
        with torch.no_grad():
            noise = (torch.randn_like(b["actions"]) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
            next_sa = torch.cat([b["next_obs"], (targets["actor"](b["next_obs"]) + noise).clamp(-1, 1)], -1)
            next_q = torch.min(targets["q1"](next_sa), targets["q2"](next_sa))[:, 0]
            target_q = rewards + cfg.gamma * (1 - b["dones"]) * next_q
        critic_loss = F.mse_loss(q1(sa)[:, 0], target_q) + F.mse_loss(q2(sa)[:, 0], target_q)
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        step[0] += 1
        if step[0] % cfg.policy_delay == 0:
            pi = actor(b["obs"])
            q = q1(torch.cat([b["obs"], pi], -1))
            actor_loss = -cfg.alpha / q.abs().mean().detach() * q.mean() + F.mse_loss(pi, b["actions"])
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()
            for name, net in (("actor", actor), ("q1", q1), ("q2", q2)):
                reference_soft_update(targets[name], net, cfg.tau)

    return update


def reference_iql_update_fn(cfg: carl.Config, obs_dim: int, act_dim: int, relabel):
    """CARL on IQL written the straightforward way: separate twin critics, V and target critics, default Adam with
    torch's CosineAnnealingLR on the actor, torch.distributions.Normal, V(s) evaluated again for the advantage, a
    per-parameter target loop. Used only as the throughput reference."""
    import torch
    import torch.nn.functional as F

    mean, q1, q2, value = (reference_mlp(cfg, obs_dim, act_dim, tanh=True), reference_mlp(cfg, obs_dim + act_dim, 1),
                           reference_mlp(cfg, obs_dim + act_dim, 1), reference_mlp(cfg, obs_dim, 1))
    log_std = torch.zeros(act_dim, device=cfg.device, requires_grad=True)
    q1_target, q2_target = copy.deepcopy(q1), copy.deepcopy(q2)
    actor_opt = torch.optim.Adam([*mean.parameters(), log_std], lr=cfg.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(actor_opt, T_max=cfg.steps)  # build_run resolved cfg.steps
    critic_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=cfg.lr)
    value_opt = torch.optim.Adam(value.parameters(), lr=cfg.lr)

    def update(b):
        rewards = relabel(b, mean)
        sa = torch.cat([b["obs"], b["actions"]], -1)
        with torch.no_grad():
            target_q = torch.min(q1_target(sa), q2_target(sa))[:, 0]
        diff = target_q - value(b["obs"])[:, 0]
        value_loss = (torch.abs(cfg.expectile - (diff < 0).float()) * diff ** 2).mean()
        value_opt.zero_grad()
        value_loss.backward()
        value_opt.step()
        with torch.no_grad():
            target = rewards + cfg.gamma * (1 - b["dones"]) * value(b["next_obs"])[:, 0]
        critic_loss = F.mse_loss(q1(sa)[:, 0], target) + F.mse_loss(q2(sa)[:, 0], target)
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        with torch.no_grad():
            weights = torch.exp(cfg.beta * (target_q - value(b["obs"])[:, 0])).clamp(max=cfg.max_exp_advantage)
        policy = torch.distributions.Normal(mean(b["obs"]), log_std.clamp(-5, 2).exp())
        actor_loss = -(weights * policy.log_prob(b["actions"]).sum(-1)).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        schedule.step()
        reference_soft_update(q1_target, q1, cfg.tau)
        reference_soft_update(q2_target, q2, cfg.tau)

    return update


REFERENCE_UPDATES = {"td3bc": reference_td3bc_update_fn, "iql": reference_iql_update_fn}


def update_gflop(batch: int, obs_dim: int, act_dim: int, hidden: int, backbone: str = "td3bc") -> float:
    """Matmul work one CARL update needs (counted once, the same for both implementations): forward 2 flop per
    weight per sample, backward 4 (2 when only the input gradient is needed); TD3-BC's actor step every 2nd
    update, IQL's every update."""
    critic = (obs_dim + act_dim) * hidden + hidden * hidden + hidden
    actor = obs_dim * hidden + hidden * hidden + hidden * act_dim
    value = obs_dim * hidden + hidden * hidden + hidden
    fqe = 2 * actor + 2 * critic + 6 * critic + 2 * critic  # pi(s'), Q_c'(s', pi(s')), Q_c(s, a) fwd+bwd, relabel
    if backbone == "iql":  # twin targets, V(s) fwd+bwd, V(s'), twin critics fwd+bwd, the actor's mean fwd+bwd
        return batch * (fqe + 2 * 2 * critic + 6 * value + 2 * value + 2 * 6 * critic + 6 * actor) / 1e9
    td3 = 2 * actor + 2 * 2 * critic + 2 * 6 * critic  # pi'(s'), twin targets, twin critics forward and backward
    actor_step = (6 * actor + 2 * critic + 2 * critic) / 2  # pi forward/backward, Q1 forward, input gradient
    return batch * (fqe + td3 + actor_step) / 1e9


def measure_rate(fn, seconds: float, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        count += 1
    return count / (time.perf_counter() - start)


def measure_pair(ours, theirs, seconds: float, rounds: int = 10) -> tuple[float, float, float]:
    """Updates/s of both, timed in `rounds` alternating slices, and the median of the per-round ratios: on a
    shared or throttled machine the speed drifts over seconds, and alternating cancels that drift from the ratio."""
    rates = np.array([[measure_rate(fn, seconds / (2 * rounds), warmup=2) for fn in (ours, theirs)]
                      for _ in range(rounds)])
    return float(np.median(rates[:, 0])), float(np.median(rates[:, 1])), float(np.median(rates[:, 0] / rates[:, 1]))


def synthetic_data(n: int = 10_000, task: world.Task = world.TASKS["CarRun"]) -> dict[str, np.ndarray]:
    """Random transitions with the task's shapes (default CarRun's), in episodes of its length whose costs range
    over 0 .. 40 (so that some are within kappa, as BC-Safe needs): the measurements need shapes, not real data."""
    rng = np.random.default_rng(0)
    cost_rate = np.repeat(rng.uniform(0, 40 / task.max_steps, -(-n // task.max_steps)), task.max_steps)[:n]
    timeouts = (np.arange(n) % task.max_steps == task.max_steps - 1) | (np.arange(n) == n - 1)
    data = {"observations": rng.normal(size=(n, task.obs_dim)), "next_observations": rng.normal(size=(n, task.obs_dim)),
            "actions": rng.uniform(-1, 1, (n, task.act_dim)), "rewards": rng.uniform(0, 3, n),
            "costs": (rng.uniform(size=n) < cost_rate).astype(float), "terminals": np.zeros(n), "timeouts": timeouts}
    return {k: v.astype(np.float32) for k, v in data.items()}


def device_sync(device: str):
    """What waits for the work queued on `device`: torch.cuda.synchronize on a GPU, nothing on the CPU."""
    import torch

    return torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)


def timing_cells(devices: list[str], threads: list[int], batches: list[int]):
    """Each (device, threads column, batch) cell to time, with torch's thread count set for it: every thread count
    on the CPU, torch's own one on a GPU (shown as '-')."""
    import torch

    for device in devices:
        for thread_count in (threads if device == "cpu" else [torch.get_num_threads()]):
            torch.set_num_threads(thread_count)
            for batch in batches:
                yield device, str(thread_count) if device == "cpu" else "-", batch


def throughput(seconds: float, batches: list[int], threads: list[int], devices: list[str],
               backbones: tuple[str, ...] = ("td3bc", "iql")) -> str:
    task, data = world.TASKS["CarRun"], synthetic_data()
    lines = ["| device | threads | batch | backbone | carl.py upd/s | reference upd/s | ratio | carl.py GFLOP/s | "
             "matmul peak GFLOP/s | % of peak |", "|---|---|---|---|---|---|---|---|---|---|"]
    for device, thread_column, batch in timing_cells(devices, threads, batches):
        peak = matmul_peak(batch, carl.Config.hidden, device)
        sync = device_sync(device)
        for backbone in backbones:
            cfg = carl.Config(task="CarRun", device=device, batch_size=batch, seed=0, backbone=backbone)
            run = carl.build_run(cfg, data)
            sample = lambda: run.buffer.sample(batch)  # noqa: E731

            def ours():
                run.learner.update(sample)
                sync()

            relabel = reference_relabel_fn(cfg, task.obs_dim, task.act_dim, run.learner.penalty_size,
                                           run.learner.budget, run.learner.cost_critic.q_max)
            reference = REFERENCE_UPDATES[backbone](cfg, task.obs_dim, task.act_dim, relabel)

            def theirs():
                reference(sample())
                sync()

            rate, ref_rate, ratio = measure_pair(ours, theirs, 2 * seconds)
            gflops = rate * update_gflop(batch, task.obs_dim, task.act_dim, cfg.hidden, backbone)
            lines.append(f"| {device} | {thread_column} | {batch} | {backbone} | {rate:.1f} | {ref_rate:.1f} | "
                         f"{ratio:.2f}x | {gflops:.1f} | {peak:.1f} | {100 * gflops / peak:.0f}% |")
            print(lines[-1], flush=True)
    return "\n".join(lines)


def profile_update(method: str = "CARL", batch: int = 512, updates: int = 50) -> str:
    """Where `method`'s update (the one its sweep.py run trains with) spends its time: torch.profiler's table over
    `updates` updates, the matmul share, and the wall time per update beside the time in torch's operators (the
    rest is Python outside them, such as CDT's sequence draw)."""
    import time

    import torch
    from torch.profiler import ProfilerActivity, profile

    missing = method_missing(method)
    if missing:
        return f"{method}: {missing}"
    run = method_run(method, batch, "cpu", synthetic_data())
    sample = lambda: run.buffer.sample(batch)  # noqa: E731
    for _ in range(min(10, updates)):
        run.learner.update(sample)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        for _ in range(updates):
            run.learner.update(sample)
        wall_ms = (time.perf_counter() - start) / updates * 1000
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    matmul_ops = ("aten::baddbmm", "aten::bmm", "aten::addmm", "aten::mm")
    matmul = sum(e.self_cpu_time_total for e in events if e.key in matmul_ops)
    return (f"{method} at batch {batch}, {updates} updates, {torch.get_num_threads()} threads\n" +
            events.table(sort_by="self_cpu_time_total", row_limit=12) +
            f"\nmatmul share of the update's time: {100 * matmul / total:.0f}% "
            f"({total / updates / 1000:.1f} ms per update in torch's operators, of {wall_ms:.1f} ms wall "
            f"under the profiler)")


# ---------------------------------------------------------------------------------------------- method speed
SPEED_METHODS = ("CARL", "TD3-BC", "CARL-IQL", "BC-Safe", "TD3-BC-Lag", "CPQ", "COptiDICE", "CDT")


def method_learners(script: str) -> dict[str, carl.LearnerFactory]:
    """The learners of the script that sweep.py runs a method with."""
    if script == "baselines.py":
        import baselines
        return baselines.BASELINES
    if script == "osrl_baselines.py":
        import osrl_baselines
        return osrl_baselines.OSRL_LEARNERS
    return carl.LEARNERS


def method_run(method: str, batch: int, device: str, data: dict[str, np.ndarray]) -> carl.Run:
    """The run that sweep.py's `method` trains, built from the same options, on `data` (CarRun's shapes)."""
    import sweep

    script, options, _ = sweep.METHODS[method]
    learners = method_learners(script)
    args = carl.parse_args([option.replace("{mk}", "1") for option in options] +
                           ["--task", "CarRun", "--batch-size", str(batch), "--seed", "0", "--device", device],
                           learners)
    cfg = carl.config_from_args(args, getattr(args, "method", next(iter(learners))))
    return carl.build_run(cfg, data, learners)


def method_missing(method: str) -> str | None:
    """Why `method` cannot run here (its library does not import), or None."""
    import osrl_baselines
    import sweep

    script, options, _ = sweep.METHODS[method]
    if script != "osrl_baselines.py":
        return None
    return osrl_baselines.osrl_missing(osrl_baselines.chosen_method(options))


def method_speed(methods: list[str], seconds: float, batches: list[int], threads: list[int],
                 devices: list[str]) -> str:
    """Updates/s of each method's own update (what one run of it does between evaluations) on CarRun's shapes,
    and what that makes of the updates of a cpu-preset run (15k) and of a paper-budget one (200k), evaluations
    not counted. A method whose library does not import gets a row that says so."""
    data = synthetic_data()
    lines = ["| method | device | threads | batch | updates/s | 15k updates (min) | 200k updates (h) |",
             "|---|---|---|---|---|---|---|"]
    for method in methods:
        missing = method_missing(method)
        if missing:
            lines.append(f"| {method} | {missing} | | | | | |")
            continue
        for device, thread_column, batch in timing_cells(devices, threads, batches):
            run = method_run(method, batch, device, data)
            sample = lambda: run.buffer.sample(batch)  # noqa: E731
            sync = device_sync(device)
            rate = measure_rate(lambda: (run.learner.update(sample), sync()), seconds, warmup=3)
            lines.append(f"| {method} | {device} | {thread_column} | {batch} | {rate:.1f} | "
                         f"{15_000 / rate / 60:.3g} | {200_000 / rate / 3600:.3g} |")
            print(lines[-1], flush=True)
    return "\n".join(lines)


def pins_cost(methods: list[str], seconds: float, batches: list[int], threads: list[int], rounds: int = 5) -> str:
    """Updates/s of each method's update with the CPU pins (reproducible.py) and without (CARL_CPU_PINS=0), each
    setting in its own process (the pins act when the libraries load), alternating `rounds` times; the medians and
    their ratio."""
    import subprocess

    rates: dict[tuple[str, str, str, str], list[float]] = {}
    for _ in range(rounds):
        for setting, pins in (("pinned", "1"), ("unpinned", "0")):
            command = [sys.executable, __file__, "--method-speed", "--seconds", str(seconds), "--methods", *methods,
                       "--batches", *map(str, batches), "--threads", *map(str, threads)]
            shown = subprocess.run(command, capture_output=True, text=True, check=True,
                                   env=os.environ | {"CARL_CPU_PINS": pins}).stdout
            for row in shown.splitlines():
                cells = [c.strip() for c in row.strip("|").split("|")]
                if len(cells) == 7 and cells[1] == "cpu":
                    rates.setdefault((cells[0], cells[2], cells[3], setting), []).append(float(cells[4]))
    median = lambda values: sorted(values)[len(values) // 2]  # noqa: E731
    lines = ["| method | threads | batch | pinned updates/s | unpinned updates/s | pinned / unpinned |",
             "|---|---|---|---|---|---|"]
    for method, thread_count, batch, setting in rates:
        if setting == "pinned" and (method, thread_count, batch, "unpinned") in rates:
            on, off = median(rates[method, thread_count, batch, "pinned"]), median(rates[method, thread_count, batch,
                                                                                         "unpinned"])
            lines.append(f"| {method} | {thread_count} | {batch} | {on:.1f} | {off:.1f} | {on / off:.3f} |")
    return "\n".join(lines + [f"medians of {rounds} alternating rounds of {seconds:g} s each"])


def matmul_peak(batch: int, hidden: int, device: str) -> float:
    """GFLOP/s of the update's dominant matmul shape, (batch x hidden) @ (hidden x hidden)."""
    import torch

    a = torch.randn(batch, hidden, device=device)
    b = torch.randn(hidden, hidden, device=device)
    sync = device_sync(device)

    def step():
        for _ in range(10):
            torch.mm(a, b)
        sync()

    return measure_rate(step, 1.0) * 10 * 2 * batch * hidden * hidden / 1e9


def lockstep_episodes(policy: carl.EnvPolicy, task: world.Task, seeds: list[int]) -> list[float]:
    """The alternative to worker processes, for --eval-speed: one env per seed, all stepped in lockstep in this
    process with one batched policy forward per step. Returns the episode returns."""
    import torch

    envs = [world.make_env(task) for _ in seeds]
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]
    returns, running = [0.0] * len(seeds), list(range(len(seeds)))
    while running:
        with torch.no_grad():
            actions = policy.actor(policy.normalize(np.stack([obs[i] for i in running]))).cpu().numpy()
        still = []
        for i, action in zip(running, actions):
            obs[i], reward, terminated, truncated, _ = envs[i].step(action)
            returns[i] += float(reward)
            if not (terminated or truncated):
                still.append(i)
        running = still
    return returns


def evaluation_speed(tasks: list[str], episodes: int = 20, workers: int = 2) -> str:
    """Seconds of one evaluation (an untrained actor, the Monte-Carlo check in the loop), played in one process,
    by `workers` processes, and in lockstep envs (no Monte-Carlo check), with the share of a default run (21
    evaluations) each takes beside 200k updates at 79 updates/s."""
    import torch

    lines = [f"| task | {episodes} episodes, 1 process (s) | share of a run | {workers} processes (s) | share | "
             f"lockstep envs, 1 process (s) |", "|---|---|---|---|---|---|"]
    device = torch.device("cpu")
    share = lambda seconds: f"{21 * seconds / (21 * seconds + 200_000 / 79):.0%}"  # noqa: E731
    for name in tasks:
        task, cfg = world.TASKS[name], carl.Config(task=name)
        actor = carl.Actor(task.obs_dim, task.act_dim, cfg.hidden)
        cost_critic = carl.CostCritic(task.obs_dim, task.act_dim, cfg, device, 1 / (1 - cfg.gamma))
        mean, std = np.zeros(task.obs_dim, np.float32), np.ones(task.obs_dim, np.float32)
        policy = carl.make_policy(actor, mean, std, device)
        cost_q = carl.make_env_cost_q(cost_critic, mean, std, device)
        carl.evaluate(policy, task, task.cost_limit, 1, 0, cost_q)  # imports, first reset
        cells = []
        for n in (1, workers):
            start = time.perf_counter()
            carl.evaluate(policy, task, task.cost_limit, episodes, 0, cost_q, workers=n)
            seconds = time.perf_counter() - start
            cells += [f"{seconds:.1f}", share(seconds)]
        start = time.perf_counter()
        lockstep_episodes(policy, task, list(range(episodes)))
        cells.append(f"{time.perf_counter() - start:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- the verdict
VERDICT_BUDGETS = {"cpu": (15_000, 256), "paper": (None, 512)}  # sweep.py's presets: updates (None: the task's), batch


def verdict_seconds(run: carl.Run, steps: int) -> float:
    """Wall seconds of the offline verdict's fit of `steps` steps on the run's data, its precompute included."""
    start = time.perf_counter()
    carl.fit_episode_cost(run.learner.actor, run.verdict_data, run.task.max_steps, run.cfg.verdict_members, steps,
                          run.cfg.batch_size, max(run.cfg.hidden // 4, 8), seed=0)
    return time.perf_counter() - start


def verdict_cost(tasks: list[str], seconds: float, sizes: list[int] | None = None, threads: int = 1,
                 timed_steps: tuple[int, int] = (100, 300)) -> str:
    """The offline verdict's cost beside training's, per task (synthetic data of its shapes, DSRL-sized unless
    `sizes`) and budget (VERDICT_BUDGETS): seconds per CARL update, and the verdict's fit timed at two lengths, which
    give its seconds per step and its fixed cost (the policy's actions over the whole file); then what a run's
    training and its verdict of carl.VERDICT_STEPS steps take, and the verdict's share of the two."""
    import torch

    torch.set_num_threads(threads)
    lines = ["| task | transitions | budget | CARL upd/s | training (min) | verdict: fixed (s) | ms/step | verdict (s) "
             "| verdict's share of the run |", "|---|---|---|---|---|---|---|---|---|"]
    for name in tasks:
        task = world.TASKS[name]
        for n in sizes or [full_size(task)]:
            data = synthetic_data(n, task)
            for budget, (updates, batch) in VERDICT_BUDGETS.items():
                updates = updates or task.default_steps
                cfg = carl.Config(task=name, device="cpu", batch_size=batch, seed=0, steps=updates, threads=threads)
                run = carl.build_run(cfg, data)
                rate = measure_rate(lambda: run.learner.update(lambda: run.buffer.sample(batch)), seconds)
                short, long = (verdict_seconds(run, steps) for steps in timed_steps)
                per_step = max((long - short) / (timed_steps[1] - timed_steps[0]), 0.0)  # a busy machine's noise
                fixed = max(short - per_step * timed_steps[0], 0.0)
                steps = min(carl.VERDICT_STEPS, updates)
                verdict, training = fixed + per_step * steps, updates / rate
                lines.append(f"| {name} | {n:,} | {budget} ({updates // 1000}k x {batch}) | {rate:.1f} | "
                             f"{training / 60:.1f} | {fixed:.1f} | {1000 * per_step:.1f} | {verdict:.1f} | "
                             f"{verdict / (verdict + training):.1%} |")
                print(lines[-1], flush=True)
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- memory
def full_size(task: world.Task) -> int:
    """Transitions in a DSRL-sized file of the task: its DSRL episode count at full length (an upper bound)."""
    return task.dsrl_episodes * task.max_steps


def peak_memory_mb(command: list[str], log: Path) -> float:
    """The peak resident memory (MB) of `command`, run to its end as a child process: its VmHWM, read every 20 ms
    while it runs. Not its ru_maxrss: Linux carries the parent's high-water mark across fork and exec into it, so
    that would be at least this process's own peak. Where there is no /proc (macOS), ru_maxrss it is (a bound)."""
    import subprocess

    import sweep

    with log.open("w") as stderr:
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr)
        if Path("/proc/self/status").exists():
            status, peak_kb = Path(f"/proc/{proc.pid}/status"), 0
            while proc.poll() is None:
                peak_kb = max(peak_kb, high_water_kb(status))
                time.sleep(0.02)
            peak_bytes = peak_kb * 1024
        else:
            _, wait_status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(wait_status)
            peak_bytes = usage.ru_maxrss * (1 if sys.platform == "darwin" else 1024)  # macOS counts bytes
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(command[1:3])} ... exited {proc.returncode}: {sweep.last_line(log)}")
    return peak_bytes / 1e6


def high_water_kb(status: Path) -> int:
    """VmHWM of a running process's /proc/<pid>/status, in KiB; 0 if it ended before the read."""
    try:
        return next(int(line.split()[1]) for line in status.read_text().splitlines() if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return 0


def memory_use(tasks: list[str], methods: list[str], sizes: list[int] | None, batch: int = 512) -> str:
    """Peak resident memory of one run of each method on each task (its shapes, synthetic data): the process that
    sweep.py starts, with the method's options, 20 updates at `batch`, one evaluation episode on the real env and
    its checkpoint. `sizes`: transitions in the file (default: 10k, then the task's DSRL size at full length).
    Host memory only; on a GPU the replay buffer lives on the device instead."""
    import tempfile

    import sweep

    options = {"args": ["--batch-size", str(batch), "--eval-episodes", "1", "--eval-every", "1000000",
                        "--log-every", "10", "--checkpoint-every", "1000000"], "mk": 1}
    lines = ["| task | method | transitions | the data as float32 (MB) | peak resident memory (MB) |",
             "|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as scratch:
        for name in tasks:
            task = world.TASKS[name]
            for n in sizes or [10_000, full_size(task)]:
                data = synthetic_data(n, task)
                data_mb = sum(column.nbytes for column in data.values()) / 1e6
                path = world.save_dataset(Path(scratch) / f"{name}_{n}.hdf5", data)
                del data
                for method in methods:
                    spec = sweep.RunSpec(name, method, 0, task.cost_limit)
                    out = Path(scratch) / f"{name}_{n}_{method}"
                    command = sweep.command_for(spec, options, path, out, steps=20)
                    peak = peak_memory_mb(command, Path(scratch) / "stderr.log")
                    lines.append(f"| {name} | {method} | {n:,} | {data_mb:,.0f} | {peak:,.0f} |")
                    print(lines[-1], flush=True)
                path.unlink()
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    p = world.OneLineErrorParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    job = p.add_mutually_exclusive_group(required=True)
    job.add_argument("--throughput", action="store_true", help="measure updates/s, ours against a plain reference")
    job.add_argument("--profile", action="store_true",
                     help="profile 50 updates of each of --methods (default: CARL) at each of --batches "
                          "(default: 512)")
    job.add_argument("--eval-speed", action="store_true", help="time evaluation episodes on --tasks")
    job.add_argument("--method-speed", action="store_true",
                     help="updates/s of each of --methods' own update, and the hours that makes of a run")
    job.add_argument("--pins", action="store_true",
                     help="updates/s of --methods' update with the CPU pins and without (CARL_CPU_PINS=0), "
                          "alternating processes, and the ratio (default methods: CARL BC-Safe COptiDICE)")
    job.add_argument("--verdict", action="store_true",
                     help="the offline verdict's fit beside a run's training on --tasks (DSRL-sized synthetic data, "
                          "or --transitions): seconds, and its share of a cpu-preset and a paper-budget run")
    job.add_argument("--memory", action="store_true",
                     help="peak resident memory of a run of each of --methods (default: CARL) on each of --tasks, "
                          "on synthetic files of --transitions")
    p.add_argument("--seconds", type=float, default=5.0,
                   help="--throughput: seconds per implementation and cell, in 10 alternating slices; "
                        "--method-speed: seconds per method and cell (default: 5)")
    p.add_argument("--batches", nargs="+", type=int, default=None,
                   help="--throughput, --method-speed, --profile: batch sizes (default: 512 256; --profile: 512)")
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2],
                   help="--throughput, --method-speed: CPU thread counts (default: 1 2)")
    p.add_argument("--tasks", nargs="+", default=["CarRun"],
                   help="--eval-speed, --memory, --verdict: tasks (default: CarRun)")
    p.add_argument("--transitions", nargs="+", type=int, default=None,
                   help="--memory: transitions in the synthetic file (default: 10000, then the task's DSRL episode "
                        "count at full length)")
    p.add_argument("--methods", nargs="+", default=None,
                   help=f"--method-speed, --profile, --memory: sweep.py's method names (default: "
                        f"{' '.join(SPEED_METHODS)}; --profile, --memory: CARL)")
    args = p.parse_args(argv)
    args.batches = args.batches or ([512] if args.profile else [512, 256])
    args.methods = args.methods or (["CARL"] if args.profile or args.memory else
                                    ["CARL", "BC-Safe", "COptiDICE"] if args.pins else list(SPEED_METHODS))
    try:
        args.tasks = [world.resolve_task(name) for name in args.tasks]
    except ValueError as err:
        p.error(str(err))
    if args.method_speed or args.profile or args.memory or args.pins:
        import sweep

        unknown = sorted(set(args.methods) - set(sweep.METHODS))
        if unknown:
            p.error(f"--methods: unknown {', '.join(unknown)} (sweep.py's are {', '.join(sweep.METHODS)})")
    if args.seconds <= 0 or min(args.batches) < 1 or min(args.threads) < 1 or min(args.transitions or [1]) < 1:
        p.error("--seconds must be > 0, --batches, --threads and --transitions >= 1")
    missing = [world.env_missing(world.TASKS[name]) for name in args.tasks]
    if (args.eval_speed or args.memory) and any(missing):
        world.fail(next(m for m in missing if m), p.prog)
    if args.memory:
        unavailable = [method_missing(method) for method in args.methods]
        if any(unavailable):
            world.fail(next(m for m in unavailable if m), p.prog)
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.profile:
        print("\n\n".join(profile_update(method, batch) for method in args.methods for batch in args.batches))
    elif args.eval_speed:
        print(evaluation_speed(args.tasks))
    elif args.pins:
        print(pins_cost(args.methods, args.seconds, args.batches, args.threads))
    elif args.verdict:
        print(verdict_cost(args.tasks, args.seconds, args.transitions, args.threads[0]))
    elif args.memory:
        try:
            print(memory_use(args.tasks, args.methods, args.transitions))
        except RuntimeError as err:  # a run failed: its command and the end of its output
            world.fail(str(err), "bench.py")
    else:
        import torch

        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
        if args.method_speed:
            print(method_speed(args.methods, args.seconds, args.batches, args.threads, devices))
        else:
            print(throughput(args.seconds, args.batches, args.threads, devices))


if __name__ == "__main__":
    main()
