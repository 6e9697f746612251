"""Errors a user can fix. The CLIs print only their message (no traceback) and exit with status 2."""


class MosVlaError(Exception):
    """Base class for errors a user can fix; the message says what was wrong and what to do."""


class InvalidInputError(MosVlaError, ValueError):
    """Bad array input: NaN/inf values, wrong shapes, empty masks."""


class NonFiniteActionError(InvalidInputError):
    """A forward gave NaN/inf actions (a robot never receives them). rows: the rows of the batch that did;
    actions: the batch's actions (B, d_a), whose other rows are finite and may be used."""

    def __init__(self, message: str, rows: list[int] | None = None, actions: object = None):
        super().__init__(message)
        self.rows, self.actions = list(rows or []), actions


class DataNotFoundError(MosVlaError, FileNotFoundError):
    """A data directory or dataset that should exist does not."""


class UnknownDatasetError(MosVlaError, KeyError):
    """A dataset name that no config or data directory knows."""

    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0]) if self.args else ""


class CheckpointNotFoundError(MosVlaError, FileNotFoundError):
    """A checkpoint directory holding no checkpoint."""


class SolverError(MosVlaError, RuntimeError):
    """A numerical solver failed on valid input; the message names the dataset and another solver to try."""


class TrainingDivergedError(MosVlaError, RuntimeError):
    """Too many consecutive train steps with a non-finite loss or gradient."""


class WorkdirLockedError(MosVlaError, RuntimeError):
    """Another live training process holds the workdir."""


class CheckpointError(MosVlaError, RuntimeError):
    """No checkpoint of a run restores, or saving one failed."""


class ConfigMismatchError(MosVlaError, ValueError):
    """A resumed run's config differs from the one its checkpoints were trained with."""


class SimulatorNotInstalledError(MosVlaError, ImportError):
    """An optional simulator (the `sim` extra) is not installed; the message says how to install it."""
