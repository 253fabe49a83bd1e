"""The `onevla` command line: one entry point, a verb per job, each verb a frozen dataclass config (tyro).

`onevla generate --suite bridge --episodes 50 --workers 2 --out runs/data/bridge`, `onevla data check DIR`,
`onevla eval --policy expert random --suite bridge --out runs/eval`, `onevla bench --json runs/bench.json`.
The resolved config is saved next to every output by the verb itself.
"""

import sys

import tyro

from onevla.errors import OneVLAError
from onevla.eval.evaluate import EvalConfig, evaluate


def _commands() -> dict:
    """Verb -> (config class, function). Imported here so `onevla --help` lists every verb."""
    from onevla.eval.dagger import generate_main
    from onevla.eval.probe import ProbeConfig, probe_main
    from onevla.eval.server import ServeConfig, serve_main
    from onevla.sim.recording.generate import GenerateConfig
    from onevla.tools.ablate import AblateConfig, ablate_main
    from onevla.tools.bench import BenchConfig, bench_main
    from onevla.tools.data_cmd import DataConfig, data_main
    from onevla.tools.demo import DemoConfig, demo_main
    from onevla.tools.tokenizer_cmd import TokenizerConfig, tokenizer_main
    from onevla.tools.view import ViewConfig, view_main
    from onevla.train.config import TrainConfig
    from onevla.train.trainer import train_main

    return {
        "generate": (GenerateConfig, generate_main),
        "data": (DataConfig, data_main),
        "train": (TrainConfig, train_main),
        "eval": (EvalConfig, evaluate),
        "probe": (ProbeConfig, probe_main),
        "serve": (ServeConfig, serve_main),
        "view": (ViewConfig, view_main),
        "demo": (DemoConfig, demo_main),
        "ablate": (AblateConfig, ablate_main),
        "bench": (BenchConfig, bench_main),
        "tokenizer": (TokenizerConfig, tokenizer_main),
    }


def main(argv: list[str] | None = None) -> None:
    """Parse and run a verb. A project error (a user's mistake, or a fault the verb detected and named) is
    printed as one line on stderr with exit status 2 (1 for an unmet `eval --require`: its `exit_code`),
    never as a traceback; Ctrl-C exits with 130."""
    commands = _commands()
    config = tyro.extras.subcommand_cli_from_dict(
        {verb: cls for verb, (cls, _) in commands.items()}, prog="onevla", args=argv
    )
    for verb, (cls, run) in commands.items():
        if isinstance(config, cls):
            try:
                run(config)
            except OneVLAError as exc:
                print(f"onevla {verb}: error: {exc}", file=sys.stderr, flush=True)
                raise SystemExit(getattr(exc, "exit_code", 2)) from None
            except KeyboardInterrupt:
                print(f"onevla {verb}: interrupted", file=sys.stderr, flush=True)
                raise SystemExit(130) from None
            return


if __name__ == "__main__":
    main()
