"""The project's one exception root. Messages say what was wrong and what would be right."""


class OneVLAError(Exception):
    """Root of every error the project raises on purpose."""


class ConfigError(OneVLAError, ValueError):
    """A configuration value is invalid (names the field and the valid choices)."""


class ActionError(OneVLAError, ValueError):
    """An action has the wrong dtype, shape or non-finite values, or (navigation) selects no command;
    rejected before it reaches the simulator."""


class EpisodeEndedError(OneVLAError, RuntimeError):
    """An env was stepped with no episode running (it terminated or was truncated, or was never reset);
    nothing moved and no metric changed: call reset()."""


class RenderError(OneVLAError, RuntimeError):
    """No usable OpenGL backend for offscreen rendering (names MUJOCO_GL and what to try)."""


class SceneError(OneVLAError, ValueError):
    """A scene or episode could not be built as asked (for example an impossible object layout)."""


class DataError(OneVLAError, ValueError):
    """A dataset on disk or a frame handed to the writer is not what the format requires (names the file or
    feature, and what was expected)."""


class EvalError(OneVLAError, RuntimeError):
    """An evaluation cannot produce a result it could stand behind: a policy that does not load or act, or
    episodes that crashed (they are never counted as failures)."""


class CheckpointError(OneVLAError, ValueError):
    """A checkpoint's file is missing, cut short, not valid JSON, holds a value of the wrong type, or does not
    fit the checkpoint's other files (names the file and what is wrong)."""
