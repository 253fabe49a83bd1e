"""Keys of the batch dict the processor makes and the model reads (one definition, imported everywhere)."""

INPUT_IDS = "input_ids"  # int64 (B, L), right-padded
ATTENTION_MASK = "attention_mask"  # int64 (B, L), 1 = real token
MM_TOKEN_TYPE_IDS = "mm_token_type_ids"  # int64 (B, L): 0 text, 1 image (M-RoPE needs it)
PIXEL_VALUES = "pixel_values"  # float32 (patches, C * temporal * patch * patch): Qwen's flattened patches
IMAGE_GRID_THW = "image_grid_thw"  # int64 (images, 3): (t, h, w) in patches, images in sequence order
LABELS = "labels"  # int64 (B, L): next-token targets at their own positions, -100 where unsupervised
IS_VQA = "is_vqa"  # bool (B,): labels are a VQA answer (L_vlm), else the <text> span (L_text)
HAS_ACTION = "has_action"  # bool (B,): the sample supervises an action chunk
TASK_IS_NAV = "task_is_nav"  # bool (B,): navigation sample (else manipulation)
STATE = "state"  # float32 (B, S), normalised
ACTIONS = "actions"  # float32 (B, T, A), normalised; zeros where has_action is False
CHUNK_MASK = "chunk_mask"  # float32 (B, T): 1 for steps inside the episode, 0 for padding past its end
KEYPOINTS = "keypoints"  # float32 (B, K): image keypoints to supervise (training); zeros where absent
HAS_KEYPOINTS = "has_keypoints"  # bool (B,): the sample supervises its keypoints

TENSOR_KEYS = (INPUT_IDS, ATTENTION_MASK, MM_TOKEN_TYPE_IDS, PIXEL_VALUES, IMAGE_GRID_THW, LABELS, IS_VQA,
               HAS_ACTION, TASK_IS_NAV, STATE, ACTIONS, CHUNK_MASK, KEYPOINTS, HAS_KEYPOINTS)  # fmt: skip
IGNORE_INDEX = -100  # label of an unsupervised position (torch's cross-entropy default)
