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


class RequirementError(EvalError):
    """An evaluation finished, and its report is written, but a requirement on it (`--require`) was not met.
    The command line exits with status 1 for it, 2 for every other project error: a CI job can tell a
    model that missed its threshold from a run that broke."""

    exit_code = 1


class ProtocolError(OneVLAError, ValueError):
    """A message to or from a policy server is not what the wire protocol requires (names the field and
    what was expected). The server answers it with an error reply and keeps serving."""


class RemoteError(OneVLAError, RuntimeError):
    """A policy server cannot be reached, does not answer in time, or answered with an error (names the
    server and what to do)."""
