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
