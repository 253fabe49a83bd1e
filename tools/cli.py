"""The `onevla` command line: one entry point, a verb per job, each verb a frozen dataclass config (tyro).

`onevla generate --suite bridge --episodes 50 --workers 2 --out runs/data/bridge`, `onevla data check DIR`,
`onevla eval --policy expert random --suite bridge --out runs/eval`, `onevla bench --json runs/bench.json`.
The resolved config is saved next to every output by the verb itself.
"""

import importlib
import os
import sys
import traceback

import tyro

from onevla.errors import OneVLAError

DEBUG_FLAG = "--debug"  # anywhere on the line, or ONEVLA_DEBUG=1: a project error shows its traceback too
DEBUG_VARIABLE = "ONEVLA_DEBUG"
# What `pip install onevla-sim` leaves out (the `model` extra): a verb that needs it says how to add it.
MODEL_EXTRA = ("torch", "torchvision", "transformers", "tokenizers", "safetensors", "tensorboard")

# Verb -> (module, config class, function). The modules that hold the config classes import no torch, so
# `onevla --help` and a verb's --help stay quick; a verb's function (which may need torch) is imported only
# to run it.
VERBS = {
    "generate": ("onevla.sim.recording.generate", "GenerateConfig", "onevla.eval.dagger:generate_main"),
    "data": ("onevla.tools.data_cmd", "DataConfig", "onevla.tools.data_cmd:data_main"),
    "train": ("onevla.train.config", "TrainConfig", "onevla.train.trainer:train_main"),
    "eval": ("onevla.eval.evaluate", "EvalConfig", "onevla.eval.evaluate:evaluate"),
    "probe": ("onevla.eval.probe", "ProbeConfig", "onevla.eval.probe:probe_main"),
    "serve": ("onevla.eval.server", "ServeConfig", "onevla.eval.server:serve_main"),
    "view": ("onevla.tools.view", "ViewConfig", "onevla.tools.view:view_main"),
    "demo": ("onevla.tools.demo", "DemoConfig", "onevla.tools.demo:demo_main"),
    "ablate": ("onevla.tools.ablate", "AblateConfig", "onevla.tools.ablate:ablate_main"),
    "study": ("onevla.tools.study", "StudyConfig", "onevla.tools.study:study_main"),
    "bench": ("onevla.tools.bench", "BenchConfig", "onevla.tools.bench:bench_main"),
    "tokenizer": (
        "onevla.tools.tokenizer_cmd",
        "TokenizerConfig",
        "onevla.tools.tokenizer_cmd:tokenizer_main",
    ),
}


def _attribute(module: str, name: str):
    return getattr(importlib.import_module(module), name)


def debugging(argv: list[str]) -> bool:
    """Whether a project error should show its traceback: `--debug` given, or ONEVLA_DEBUG set (not 0)."""
    return DEBUG_FLAG in argv or os.environ.get(DEBUG_VARIABLE, "").strip() not in ("", "0")


def main(argv: list[str] | None = None) -> None:
    """Parse and run a verb. A project error (a user's mistake, or a fault the verb detected and named) is
    printed as one line on stderr with exit status 2 (1 for an unmet `eval --require`: its `exit_code`),
    without a traceback unless `--debug` is on the line or ONEVLA_DEBUG=1; Ctrl-C exits with 130."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debugging(argv)
    argv = [arg for arg in argv if arg != DEBUG_FLAG]
    classes = {verb: _attribute(module, cls) for verb, (module, cls, _) in VERBS.items()}
    config = tyro.extras.subcommand_cli_from_dict(
        classes,
        prog="onevla",
        args=argv,
        description=f"OneVLA-Sim. {DEBUG_FLAG} (or {DEBUG_VARIABLE}=1) shows the traceback of an error.",
    )
    verb = next(verb for verb, cls in classes.items() if isinstance(config, cls))
    try:
        _attribute(*VERBS[verb][2].split(":"))(config)
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] not in MODEL_EXTRA:
            raise
        if debug:
            traceback.print_exc()
        print(f"onevla {verb}: error: {exc.name} is not installed; the model's libraries (torch, "
              f"torchvision, transformers) come with the model extra: pip install -e '.[model]' (or `make "
              f"test`, which installs everything)", file=sys.stderr, flush=True)  # fmt: skip
        raise SystemExit(2) from None
    except OneVLAError as exc:
        if debug:
            traceback.print_exc()
        print(f"onevla {verb}: error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(getattr(exc, "exit_code", 2)) from None
    except KeyboardInterrupt:
        print(f"onevla {verb}: interrupted", file=sys.stderr, flush=True)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
