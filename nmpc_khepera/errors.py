"""Named exception types. The CLI turns each into one line on stderr and exit code 2."""


class NmpcKheperaError(Exception):
    """Base of every error the user can cause with a bad name, value or setting."""


class ProblemError(NmpcKheperaError, ValueError):
    """A problem field is missing, malformed or out of range; the message names it."""


class UnknownNameError(NmpcKheperaError, KeyError):
    """An unknown problem, controller, reference or key; the message lists the valid ones."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""
