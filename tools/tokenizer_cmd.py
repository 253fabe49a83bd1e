"""`onevla tokenizer`: (re)build the shipped byte-level BPE tokenizer from the project's own language.

The corpus is every text a dataset holds: instructions, chain-of-thought strings and VQA questions and
answers. Without `--data`, the command first records a small corpus dataset of every suite into a
temporary directory (fixed seeds, so the corpus and hence the tokenizer are the same on every machine).
The result replaces `assets/tokenizer/tokenizer.json` (or `--out`); models trained with the old one
keep theirs, since a checkpoint carries its tokenizer files.
"""

import dataclasses
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

from onevla.errors import ConfigError


@dataclass(frozen=True)
class TokenizerConfig:
    data: tuple[str, ...] = ()  # datasets whose texts form the corpus; empty: record a small corpus first
    episodes: int = 3  # corpus recording: attempts per task per suite
    suites: tuple[str, ...] = ()  # corpus recording: suites (empty: all registered)
    vocab_size: int = 2048  # BPE vocabulary before the OneVLA tokens (the shipped one: BUILTIN_VOCAB_SIZE)
    out: str = ""  # output directory; empty: the shipped tokenizer's directory

    def __post_init__(self):
        if self.episodes <= 0:
            raise ConfigError(f"episodes must be positive; got {self.episodes}")


def dataset_texts(root: Path) -> list[str]:
    """Every text of a dataset in a fixed order: instructions, then per episode its chain of thought and
    its VQA questions and answers."""
    from onevla.sim.data import schema as S
    from onevla.sim.data.reader import DatasetReader

    reader = DatasetReader(root)
    texts = list(reader.tasks)
    for i in range(reader.num_episodes):
        texts += reader.episode(i, decode_images=False)[S.COT]
        for row in reader.vqa(i):
            texts += [row[S.VQA_QUESTION], row[S.VQA_ANSWER]]
    return [t for t in texts if t]


def record_corpus(out: Path, episodes: int, suites: tuple[str, ...]) -> list[Path]:
    from onevla.sim.recording.generate import GenerateConfig, generate
    from onevla.sim.registry import SUITES

    roots = []
    for name in suites or tuple(SUITES):
        root = out / name
        generate(GenerateConfig(suite=name, episodes=episodes, seed=0, out=str(root), image_size=56,
                                vqa_per_frame=2, progress=False))  # fmt: skip
        roots.append(root)
    return roots


def tokenizer_main(config: TokenizerConfig) -> None:
    from onevla.model.tokenizer import TOKENIZER_FILE, builtin_tokenizer_dir, train_tokenizer

    out = Path(config.out) if config.out else builtin_tokenizer_dir()
    with tempfile.TemporaryDirectory() as tmp:
        roots = [Path(d) for d in config.data] or record_corpus(Path(tmp), config.episodes, config.suites)
        texts = [t for root in roots for t in dataset_texts(root)]
    tokenizer = train_tokenizer(texts, config.vocab_size)
    out.mkdir(parents=True, exist_ok=True)
    tokenizer.backend_tokenizer.save(str(out / TOKENIZER_FILE))
    record = {**dataclasses.asdict(config), "texts": len(texts)}
    (out / "corpus.json").write_text(json.dumps(record, indent=1))
    print(f"tokenizer: {len(tokenizer)} tokens from {len(texts)} texts -> {out / TOKENIZER_FILE}")
