"""The `onevla` command line: one entry point, a verb per job, each verb a frozen dataclass config (tyro).

`onevla generate --suite bridge --episodes 50 --workers 2 --out runs/data/bridge`, `onevla data check DIR`,
`onevla eval --policy expert random --suite bridge --out runs/eval`, `onevla bench --json runs/bench.json`.
The resolved config is saved next to every output by the verb itself.
"""

import tyro

from onevla.eval.evaluate import EvalConfig, evaluate


def _commands() -> dict:
    """Verb -> (config class, function). Imported here so `onevla --help` lists every verb."""
    from onevla.eval.probe import ProbeConfig, probe_main
    from onevla.sim.data.generate import GenerateConfig, generate
    from onevla.tools.bench import BenchConfig, bench_main
    from onevla.tools.data_cmd import DataConfig, data_main
    from onevla.tools.demo import DemoConfig, demo_main
    from onevla.tools.tokenizer_cmd import TokenizerConfig, tokenizer_main
    from onevla.tools.view import ViewConfig, view_main
    from onevla.train.config import TrainConfig
    from onevla.train.trainer import train_main

    return {
        "generate": (GenerateConfig, generate),
        "data": (DataConfig, data_main),
        "train": (TrainConfig, train_main),
        "eval": (EvalConfig, evaluate),
        "probe": (ProbeConfig, probe_main),
        "view": (ViewConfig, view_main),
        "demo": (DemoConfig, demo_main),
        "bench": (BenchConfig, bench_main),
        "tokenizer": (TokenizerConfig, tokenizer_main),
    }


def main(argv: list[str] | None = None) -> None:
    commands = _commands()
    config = tyro.extras.subcommand_cli_from_dict(
        {verb: cls for verb, (cls, _) in commands.items()}, prog="onevla", args=argv
    )
    for cls, run in commands.values():
        if isinstance(config, cls):
            run(config)
            return


if __name__ == "__main__":
    main()
