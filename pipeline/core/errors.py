"""The project's exception hierarchy: every error a user can act on, with a one-line message.

Library code raises these; only the CLI turns them into a one-line message and an exit code.
"""


class PipelineError(Exception):
    """Base class: the message says what went wrong and what to do about it."""

    exit_code = 1


class UsageError(PipelineError):
    """An option or argument has a bad value."""

    exit_code = 2


class NotFoundError(PipelineError):
    """A named artefact, file or run does not exist."""

    exit_code = 3


class InputDataError(PipelineError):
    """Input data is malformed (not Comma2k19, truncated archive, corrupt file, ...)."""

    exit_code = 4


class OfflineError(PipelineError):
    """Something needs the network or weights that are not available here."""

    exit_code = 5


class LockedError(PipelineError):
    """Another run is writing the same artefact."""

    exit_code = 6


class DependencyError(PipelineError):
    """A required system package or data file is missing."""

    exit_code = 7


class ClusterError(PipelineError):
    """The distributed engine is unreachable, or a node cannot see the workspace."""

    exit_code = 9


class IncompleteError(PipelineError):
    """Part of a multi-run job failed; the parts that worked are kept (e.g. a study's seeds)."""

    exit_code = 10
