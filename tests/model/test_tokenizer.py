import pytest

from onevla.errors import ConfigError
from onevla.model.backbone import check_token_ids
from onevla.model.tokenizer import (
    BUILTIN,
    ONEVLA_TOKENS,
    QWEN_SPECIAL_TOKENS,
    add_onevla_tokens,
    load_tokenizer,
    train_tokenizer,
)
from onevla.sim.bridge.language import chain_of_thought
from onevla.sim.bridge.tasks import TASKS

LANGUAGE = [
    *(task.instruction for task in TASKS.values()),
    chain_of_thought("carry", "carrot", "plate", "plate", [0.04, -0.09, 0.0]),
    chain_of_thought("grasp", "green_cube", "yellow_cube", "green_cube", [0.0, 0.0, -0.03]),
    "What colour is the towel? blue",
]


def test_shipped_tokenizer_has_qwen_tokens_first_and_takes_the_onevla_tokens():
    tok = load_tokenizer(BUILTIN)
    assert tok.convert_tokens_to_ids(list(QWEN_SPECIAL_TOKENS)) == list(range(len(QWEN_SPECIAL_TOKENS)))
    n = len(tok)
    add_onevla_tokens(tok)
    assert len(tok) == n + len(ONEVLA_TOKENS)
    ids = tok.convert_tokens_to_ids(list(ONEVLA_TOKENS))
    assert ids == list(range(n, n + len(ONEVLA_TOKENS)))
    assert tok.pad_token_id < n and tok.eos_token_id < n and tok.bos_token_id is None
    add_onevla_tokens(tok)  # idempotent
    assert len(tok) == n + len(ONEVLA_TOKENS)


@pytest.mark.parametrize("text", LANGUAGE)
def test_shipped_tokenizer_round_trips_and_knows_the_project_language(text):
    tok = load_tokenizer(BUILTIN)
    ids = tok(text, add_special_tokens=False)["input_ids"]
    assert tok.decode(ids) == text
    # Trained on this language: about one token per word, not a byte per character.
    assert len(ids) <= 1.6 * len(text.split()) + 4


def test_onevla_tokens_are_single_tokens_inside_text():
    tok = load_tokenizer(BUILTIN)
    add_onevla_tokens(tok)
    ids = tok("<text>reach the carrot</text><action>", add_special_tokens=False)["input_ids"]
    assert ids[0] == tok.convert_tokens_to_ids("<text>") and ids[-1] == tok.convert_tokens_to_ids("<action>")


def test_training_the_tokenizer_is_deterministic():
    texts = LANGUAGE * 5
    a, b = train_tokenizer(texts, 400), train_tokenizer(texts, 400)
    assert a.backend_tokenizer.to_str() == b.backend_tokenizer.to_str()


def test_token_ids_outside_the_vocabulary_are_a_clear_error():
    with pytest.raises(ConfigError, match="outside the vocabulary"):
        check_token_ids({"eos_token_id": 151645, "pad_token_id": 0}, 600)


def test_tokenizer_source_must_be_builtin_or_a_directory(tmp_path):
    with pytest.raises(ConfigError, match="builtin"):
        load_tokenizer(str(tmp_path / "absent"))
