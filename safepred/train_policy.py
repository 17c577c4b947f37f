"""``python -m safepred.train_policy``: train a stable-baselines3 controller.

    python -m safepred.train_policy --system cartpole --steps 100000 --out dqn.zip
    python -m safepred.train_policy --config conf/examples/pendulum.yaml --algo ppo \\
        --observation env --steps 50000 --out policies/pendulum-ppo.zip

The first is the paper's DQN from pixels (slow on a CPU: CarRacing steps at ~50-80/s);
the second any SB3 algorithm on a config's system, reading the simulator's own
observations. The saved zip drives as a controller of ``kind: sb3`` (with its ``algo`` and
``observation``).
"""

from __future__ import annotations

import sys
from typing import Any, Literal

from safepred.cli import accept_fit_keys, make_parser, parse
from safepred.controllers.sb3 import train_policy
from safepred.errors import ConfigError, run_main


def parser():
    """``python -m safepred.train_policy``'s parser (a fit config's ``collect`` section
    gives the system, its settings and the image size)."""
    p = make_parser("python -m safepred.train_policy", __doc__)
    p.add_argument("--system", type=str | None, default=None,
                   help="a built-in system or a System class path (default: the config's)")
    p.add_argument("--system_kwargs", type=dict[str, Any] | None, default=None,
                   help="the system's settings (default: the config's)")
    p.add_argument("--algo", type=str, default="dqn", help="the SB3 algorithm (dqn, ppo, sac...)")
    p.add_argument("--observation", type=Literal["frames", "env"], default="frames",
                   help="what the policy reads: the camera frames or the env's observations")
    p.add_argument("--steps", type=int, default=100_000, help="training steps")
    p.add_argument("--out", type=str, required=True, help="where to save the SB3 zip")
    p.add_argument("--size", type=int | None, default=None,
                   help="image size (default: the config's image_size, else 64)")
    p.add_argument("--frames", type=int, default=2, help="stacked frames")
    p.add_argument("--max_steps", type=int, default=500, help="steps per training episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--collect", type=dict[str, Any] | None, default=None,
                   help="a fit config's collect section (read from --config)")
    return accept_fit_keys(p)


def _main(argv: list[str] | None) -> None:
    args = parse(parser(), argv)
    collect = args.collect or {}
    system = args.system or collect.get("system")
    if not system:
        raise ConfigError("train-policy needs --system (a built-in or a System class path) "
                          "or --config with a collect.system")
    kwargs = args.system_kwargs if args.system_kwargs is not None else \
        (collect.get("system_kwargs") or {} if not args.system else {})
    size = args.size or int(collect.get("image_size") or 64)
    path = train_policy(system, args.steps, args.out, args.algo, args.observation, size,
                        args.frames, args.seed, kwargs, max_steps=args.max_steps)
    print(f"saved {path}")


def main(argv: list[str] | None = None) -> int:
    return run_main(_main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
