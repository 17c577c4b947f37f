"""Distil a privileged expert into a CNN policy that sees only frames (DAgger).

Iteration 0 drives with the expert; later iterations drive with the learner (the expert
takes over with chance ``beta**iteration``), and every visited frame is relabelled with
the expert's action, so the learner also learns to recover from its own mistakes.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from safepred.controllers.cnn import CNNPolicy, ImagePolicyController, frames_to_tensor
from safepred.systems.base import System


def _resize_stack(stack: np.ndarray, size: int) -> np.ndarray:
    t = frames_to_tensor(stack[None], size)[0]  # (3F, s, s)
    return (t * 255).round().clamp(0, 255).to(torch.uint8).numpy()


@contextlib.contextmanager
def deterministic(threads: int = 1):
    """Bit-reproducible CPU training inside the block: one thread (a multi-threaded CPU
    reduction sums in a schedule-dependent order) and deterministic algorithms only."""
    old_threads, old_det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(old_det)
        torch.set_num_threads(old_threads)


def distill(
    system: System,
    iterations: int = 3,
    episodes_per_iteration: int = 4,
    max_steps: int = 400,
    epochs: int = 4,
    frames: int = 1,
    policy_size: int = 32,
    beta: float = 0.5,
    expert_noise: float = 0.1,
    batch_size: int = 128,
    lr: float = 1e-3,
    seed: int = 12345,
    progress: bool = True,
) -> ImagePolicyController:
    """Train a frames-only CNN policy that imitates ``system.expert_action``.

    Args:
        system: the env; its expert reads the true state and only labels frames.
        iterations: DAgger rounds (1 = plain behaviour cloning).
        expert_noise: noise on the executed expert action in round 0, to visit off-centre
            states whose corrective labels the learner needs.
        frames, policy_size: the learner's input (stacked frames, resized side).

    The same arguments give the same policy, bit for bit, on one machine (see
    ``deterministic``), so the same collect config and seed give the same episodes.
    """
    with deterministic():
        return _distill(system, iterations, episodes_per_iteration, max_steps, epochs, frames,
                        policy_size, beta, expert_noise, batch_size, lr, seed, progress)


def _distill(system, iterations, episodes_per_iteration, max_steps, epochs, frames,
             policy_size, beta, expert_noise, batch_size, lr, seed, progress):
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    space = system.action_space
    discrete = system.discrete_actions
    low = None if discrete else space.low
    high = None if discrete else space.high
    policy = CNNPolicy(system.action_dim, frames, policy_size, discrete, low, high)
    learner = ImagePolicyController(policy)
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    best_score, best_state = -1.0, None
    bar = tqdm(range(iterations), desc=f"distil {system.name}", disable=not progress)
    for it in bar:
        p_expert = 1.0 if it == 0 else beta**it
        for ep in range(episodes_per_iteration):
            frame, _ = system.reset(seed=int(rng.integers(2**31 - 1)))
            learner.reset()
            for _ in range(max_steps):
                stack = learner.stack(frame)
                expert = system.expert_action()
                xs.append(_resize_stack(stack, policy_size))
                ys.append(expert)
                if rng.random() < p_expert:
                    action = expert.copy()
                    if not discrete and expert_noise > 0:
                        action[0] += rng.normal(0, expert_noise)
                    elif discrete and rng.random() < expert_noise:
                        action[0] = rng.integers(discrete)
                else:
                    with torch.no_grad():
                        out = policy.eval()(torch.as_tensor(xs[-1][None]).float() / 255)[0]
                    action = np.array([float(out.argmax())]) if discrete else out.numpy()
                frame, _, term, trunc, _ = system.step(action)
                if term or trunc:
                    break
            del ep
        x_all = torch.as_tensor(np.stack(xs))
        y_all = torch.as_tensor(np.stack(ys)).float()
        policy.train()
        n = len(x_all)
        for _ in range(epochs):
            perm = torch.randperm(n)
            for start in range(0, n, batch_size):
                idx = perm[start : start + batch_size]
                out = policy(x_all[idx].float() / 255)
                if discrete:
                    loss = F.cross_entropy(out, y_all[idx, 0].long())
                else:
                    loss = F.mse_loss(out, y_all[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
        policy.eval()
        score = evaluate(system, learner, episodes=2, max_steps=max_steps,
                         seed=int(rng.integers(2**31 - 1)))
        if score >= best_score:
            best_score = score
            best_state = {k: v.clone() for k, v in policy.state_dict().items()}
        bar.set_postfix(samples=n, loss=float(loss.detach()), safe=f"{score:.2f}")
    policy.load_state_dict(best_state)
    return learner


def evaluate(system: System, controller, episodes: int, max_steps: int, seed: int) -> float:
    """Fraction of ``episodes * max_steps`` steps the controller spends safe (ended = unsafe)."""
    safe = 0
    for ep in range(episodes):
        frame, info = system.reset(seed=seed + ep)
        controller.reset()
        for _ in range(max_steps):
            frame, _, term, trunc, info = system.step(controller.act(frame))
            safe += int(info["safe"])
            if term or trunc:
                break
    return safe / (episodes * max_steps)
