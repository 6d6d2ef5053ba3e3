"""``python -m robot_agent.daemon [run|reset-estop] --runner module:factory ...``

The runner is named by import path (``package.module:callable``; the callable returns a StepRunner) so the
daemon stays independent of the simulation: the robot PC passes the MuJoCo executor, tests pass a fake.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

import redis

from robot_agent.daemon.agent import reset_robot_latch, run_agent
from robot_agent.daemon.config import DaemonConfig
from robot_agent.daemon.latch import LatchResetError
from robot_agent.daemon.protocol import StepRunner


def load_runner(spec: str) -> StepRunner:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise SystemExit(f"--runner must be 'module:callable', not {spec!r}")
    factory = getattr(importlib.import_module(module_name), attr)
    return factory()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m robot_agent.daemon")
    parser.add_argument("action", nargs="?", choices=("run", "reset-estop"), default="run")
    parser.add_argument("--runner", help="module:callable returning a StepRunner (required for run)")
    parser.add_argument("--config-json", help="DaemonConfig as JSON (fields not given keep defaults)")
    parser.add_argument("--redis-url")
    parser.add_argument("--prefix")
    parser.add_argument("--robot-id")
    parser.add_argument("--consumer")
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("--operator", help="reset-estop: who acknowledges the stop (audited)")
    parser.add_argument("--note", default="", help="reset-estop: why it is safe to move again (audited)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    data = DaemonConfig.model_validate_json(args.config_json).model_dump() if args.config_json else {}
    for field, value in (("redis_url", args.redis_url), ("stream_prefix", args.prefix),
                         ("robot_id", args.robot_id), ("consumer", args.consumer)):
        if value is not None:
            data[field] = value
    config = DaemonConfig.model_validate(data)
    if args.action == "reset-estop":
        try:
            cleared = reset_robot_latch(config, operator=args.operator or "", note=args.note)
        except LatchResetError as exc:
            print(f"reset-estop: {exc}", file=sys.stderr)
            return 2
        except redis.RedisError as exc:
            print(f"cannot reach redis: {exc}", file=sys.stderr)
            return 1
        print(f"stop latch cleared by {args.operator}: {cleared}" if cleared else "no stop latch was set")
        return 0
    if not args.runner:
        parser.error("run needs --runner module:callable")
    run_agent(config, load_runner(args.runner))
    return 0


if __name__ == "__main__":
    sys.exit(main())
