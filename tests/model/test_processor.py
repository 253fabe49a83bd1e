import numpy as np
import pytest
from model_helpers import image, make_processor, mani_sample, nav_sample, tiny_config, vqa_sample
from transformers import Qwen2_5_VLProcessor

from onevla.errors import ConfigError
from onevla.model import batch as B
from onevla.model.processor import history_indices


def _decoded_labels(processor, batch, row: int) -> str:
    labels = batch[B.LABELS][row]
    return processor.tokenizer.decode(labels[labels != B.IGNORE_INDEX])


def test_processor_is_a_real_qwen_processor_with_the_onevla_tokens():
    processor = make_processor(tiny_config())
    assert isinstance(processor.qwen, Qwen2_5_VLProcessor)
    vocab = processor.tokenizer.get_vocab()
    assert all(t in vocab for t in ("<text>", "</text>", "<action>", "</action>", "<|image_pad|>"))


@pytest.mark.parametrize(
    ("tower", "size", "tokens"), [("cnn", 112, 49), ("qwen_vit", 112, 16), ("qwen_vit", 224, 64)]
)
def test_each_image_gets_as_many_pad_tokens_as_its_grid_has_merged_cells(tower, size, tokens):
    history = 56 if tower == "qwen_vit" else 48
    config = tiny_config(vision={"tower": tower, "image_size": size, "history_image_size": history})
    processor = make_processor(config)
    batch = processor([mani_sample(0)])
    n_pad = int((batch[B.INPUT_IDS] == processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")).sum())
    grid = batch[B.IMAGE_GRID_THW]
    assert n_pad == tokens == int(grid.prod(-1).sum()) // 4
    assert int(batch[B.MM_TOKEN_TYPE_IDS].sum()) == tokens  # M-RoPE sees them as image tokens


def test_embodied_sequence_ends_at_the_action_token_and_supervises_the_text_span():
    processor = make_processor(tiny_config())
    text = "Subtask: reach above the carrot."
    batch = processor([mani_sample(0, text=text), mani_sample(1)])
    ids = processor.tokenizer
    action = ids.convert_tokens_to_ids("<action>")
    for row in (0, 1):
        length = int(batch[B.ATTENTION_MASK][row].sum())
        assert int(batch[B.INPUT_IDS][row, length - 1]) == action
    assert _decoded_labels(processor, batch, 0) == text + "</text>"
    assert _decoded_labels(processor, batch, 1) == ""  # no text: nothing for L_text
    assert batch[B.HAS_ACTION].tolist() == [True, True] and not batch[B.IS_VQA].any()


def test_vqa_sample_supervises_the_answer_and_no_action():
    processor = make_processor(tiny_config())
    batch = processor([vqa_sample(0)])
    assert _decoded_labels(processor, batch, 0) == "white<|im_end|>"
    assert batch[B.IS_VQA].tolist() == [True] and batch[B.HAS_ACTION].tolist() == [False]
    prompt = processor.tokenizer.decode(batch[B.INPUT_IDS][0])
    assert "What colour is the plate?" in prompt and "put the carrot" not in prompt


def test_actions_and_state_come_out_normalised():
    processor = make_processor(tiny_config())
    sample = mani_sample(0)
    batch = processor([sample])
    expected = processor.normalizer.normalize_action(sample.actions)
    np.testing.assert_allclose(batch[B.ACTIONS][0].numpy(), expected)
    np.testing.assert_allclose(
        processor.unnormalize_actions(batch[B.ACTIONS][0].numpy()), sample.actions, atol=1e-6
    )
    np.testing.assert_allclose(batch[B.STATE][0].numpy(), processor.normalizer.normalize_state(sample.state))


def test_navigation_history_frames_come_first_at_the_history_size():
    config = tiny_config(max_history_frames=2)
    processor = make_processor(config)
    batch = processor([nav_sample(0, history=3)])
    grids = batch[B.IMAGE_GRID_THW].tolist()
    cell = config.vision.patch_size
    side = config.vision.history_image_size // cell
    assert grids == [[1, side, side], [1, side, side], [1, 112 // cell, 112 // cell]]  # 2 newest, then now
    assert batch[B.TASK_IS_NAV].tolist() == [True]


@pytest.mark.parametrize(
    ("t", "k", "expected"),
    [(0, 8, []), (1, 8, [0]), (3, 8, [0, 1, 2]), (9, 8, [0, 1, 2, 3, 5, 6, 7, 8]), (100, 4, [0, 33, 66, 99])],
)
def test_history_rule_is_rounded_linspace_over_earlier_frames(t, k, expected):
    assert history_indices(t, k) == expected


def test_observation_without_a_used_camera_is_a_clear_error():
    processor = make_processor(tiny_config(mani_cameras=("third_person", "wrist")))
    with pytest.raises(ConfigError, match="wrist"):
        processor([mani_sample(0)])


def test_images_of_another_size_are_resized_and_bad_images_rejected():
    processor = make_processor(tiny_config())
    sample = mani_sample(0)
    sample.images["third_person"] = image(0, 96)
    assert processor([sample])[B.IMAGE_GRID_THW].tolist() == [[1, 14, 14]]
    sample.images["third_person"] = image(0).astype(np.float32)
    with pytest.raises(ConfigError, match="uint8"):
        processor([sample])


def test_wrong_action_chunk_shape_is_a_clear_error():
    processor = make_processor(tiny_config())
    sample = mani_sample(0)
    sample.actions = sample.actions[:3]
    with pytest.raises(ConfigError, match=r"\(5, 11\)"):
        processor([sample])


def test_processor_without_normaliser_refuses_states():
    from onevla.model.processor import OneVLAProcessor

    with pytest.raises(ConfigError, match="normaliser"):
        OneVLAProcessor(tiny_config())([mani_sample(0)])
