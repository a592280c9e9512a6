"""The small error tree shared by the onboard package.

Every error carries a one-line message that names the bad field or file, so a
command-line front can print it without a traceback.
"""


class CoophaulError(Exception):
    """Base of every error coophaul raises on bad input."""


class SiteError(CoophaulError, ValueError):
    """A site map is malformed; the message names the field, e.g. ``edges[2].to``."""
