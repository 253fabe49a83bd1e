"""The project's one exception root. Messages say what was wrong and what would be right."""


class OneVLAError(Exception):
    """Root of every error the project raises on purpose."""


class ConfigError(OneVLAError, ValueError):
    """A configuration value is invalid (names the field and the valid choices)."""


class ActionError(OneVLAError, ValueError):
    """An action has the wrong shape or non-finite values; rejected before it reaches the simulator."""


class RenderError(OneVLAError, RuntimeError):
    """No usable OpenGL backend for offscreen rendering (names MUJOCO_GL and what to try)."""


class SceneError(OneVLAError, ValueError):
    """A scene or episode could not be built as asked (for example an impossible object layout)."""


class DataError(OneVLAError, ValueError):
    """A dataset on disk or a frame handed to the writer is not what the format requires (names the file or
    feature, and what was expected)."""
