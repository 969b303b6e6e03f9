"""The one exception type that user-facing code raises for bad input."""


class NpsrError(ValueError):
    """Bad input or an impossible request, with a one-line message for the user.

    The CLI prints ``npsr: error: <message>`` and exits with code 2. Messages name parameters of
    the API in backquotes (```voxel_size```); the CLI shows the flag instead (``cli.FLAGS``).
    """
