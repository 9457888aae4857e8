"""One-line usage errors: what every other module of the harness raises when a person can fix it.

Imports nothing of the project.
"""

from click.exceptions import UsageError


def fail(message: str):
    """Stop with a usage error: one line on stderr, exit code 2."""
    raise UsageError(message)
