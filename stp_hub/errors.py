"""Exception families of stp_hub.

Errors are part of the API: each says what was expected, what was found, and what to do.
Every class also derives from the builtin a caller would naturally catch (``ValueError``,
``KeyError``, ``FileNotFoundError``), so generic handlers keep working.
"""

from __future__ import annotations


class STPHubError(Exception):
    """Base class of every error stp_hub raises on purpose."""


class UnknownModelError(STPHubError, KeyError):
    """A model name that is neither registered nor a path nor ``hf-hub:owner/repo``."""

    def __str__(self) -> str:  # KeyError would repr() the message; show it as text
        return str(self.args[0]) if self.args else ""


class NoPretrainedWeightsError(STPHubError, ValueError):
    """The variant exists as an architecture, but the authors published no weights for it."""


class CheckpointError(STPHubError, ValueError):
    """A weight file that is corrupt, of an unknown container, or of a mismatched layout."""


class WeightsUnavailableError(STPHubError, FileNotFoundError):
    """Weights could not be found locally and could not (or may not) be downloaded."""


class DownloadVerificationError(CheckpointError):
    """A downloaded file whose content does not match the hash the hub announced."""


class InvalidSourceError(STPHubError, ValueError):
    """A model spec that is malformed: empty, ``hf-hub:`` without a repo, an invalid repo id."""


class SourceNotFoundError(CheckpointError, FileNotFoundError):
    """A spec that looks like a path (a weight-file suffix, a separator, ``~``) but names nothing.

    It stays a :class:`CheckpointError` (what a missing path raised before) and is also the
    ``FileNotFoundError`` a generic handler would catch.
    """


class UnsafeCheckpointError(CheckpointError):
    """A pickle that references a global outside the allow-list: refused, never run."""


class InvalidInputError(STPHubError, ValueError):
    """An image, array, tensor or argument that has no single documented reading."""


class InvalidInputTypeError(STPHubError, TypeError):
    """An input of a type stp_hub does not read (a path where an image is expected, a dict, ...)."""


class DataFileError(STPHubError, ValueError):
    """A data file (image, episode, video, cache shard) that is unreadable or not what it claims."""


class OutputBusyError(STPHubError, FileExistsError):
    """Another process is writing the same output right now; one writer wins, the other stops."""


class DeviceUnavailableError(STPHubError, RuntimeError):
    """A device that this machine does not have (``cuda`` without CUDA, ``cuda:3`` of two GPUs)."""


class OutputExistsError(STPHubError, FileExistsError):
    """An output that already exists and may not be overwritten (pass ``overwrite=True`` / ``--force``)."""


class MissingFileError(STPHubError, FileNotFoundError):
    """A file or folder stp_hub was asked to read that does not exist."""


class OutputWriteError(STPHubError, OSError):
    """Writing an output failed part-way (a full disk, a quota, a file-size limit); nothing was replaced."""


class UsageError(STPHubError, RuntimeError):
    """An object used out of order (e.g. ``step()`` before ``reset()``), or a state no input can fix."""
