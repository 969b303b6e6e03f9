"""The one exception type that user-facing code raises for bad input, and the warning of an open cloud."""


class NpsrError(ValueError):
    """Bad input or an impossible request, with a one-line message for the user.

    The CLI prints ``npsr: error: <message>`` and exits with code 2. Messages name parameters of
    the API in backquotes (```voxel_size```); the CLI shows the flag instead (``cli.FLAGS``).
    """


class OpenCloudWarning(UserWarning):
    """A closed mesh of a cloud that looks open (a single scan, a patch, a cut): much of its area lies
    far from every point (``trim.unsupported_share``). The bench, which scores closed meshes, ignores it."""
