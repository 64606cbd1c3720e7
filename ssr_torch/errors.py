"""Errors that ssr_torch reports to a user.

Every check of user input raises :class:`InputError` naming the configuration field
(``field``) and the reason. The command-line entry points catch it, print one line and exit
with a non-zero status; library users get an ordinary exception.
"""

from __future__ import annotations

#: exit status of the command-line entry points: bad input (one line on stderr, no results)
EXIT_INPUT = 2
#: the run's own Monte Carlo check refuted its certificate (results written, ``certified: false``)
EXIT_REFUTED = 3
#: interrupted by SIGINT (during the value iteration the iterate is written; before it, nothing)
EXIT_INTERRUPTED = 130


class SsrError(Exception):
    """Base class of every error ssr_torch raises on purpose."""


class InputError(SsrError, ValueError):
    """A user-supplied value is invalid.

    Args:
        field: dotted name of the offending field, as the user wrote it (``system.noise_cov``).
        reason: why the value is refused, one sentence.
    """

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


class InfeasibleError(InputError):
    """A requested certificate cannot be reached with the given settings (e.g. δ2 = 0).

    Args: as :class:`InputError`: field (the setting to change) and reason.
    """
