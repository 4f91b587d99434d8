"""One exception type for everything a user can get wrong, so the CLI can print it without a traceback."""


class CookstateError(Exception):
    """Bad input or a model folder that cannot be trusted; the message names the file, frame or argument."""

    exit_code = 2


class UndecodableImage(CookstateError):
    """One frame whose data is not an image (a corrupt JPEG, a message cut short), unlike an encoding that
    cannot be read at all: skipped by the bad-frame policy of every source (sampling.UndecodableFrames)."""


class SourceTimedOut(CookstateError):
    """A live source that did not open within --timeout: a timeout, as `detect --live` reports one."""

    exit_code = 3


class NodeFailed(CookstateError):
    """The ROS node's frames keep failing: it ends (exit 1) so that roslaunch's `respawn` can act."""

    exit_code = 1
