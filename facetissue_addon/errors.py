"""The one error type the core raises; operators turn it into a report."""


class FaceTissueError(Exception):
    """A problem the artist can act on: the message names the file and what is wrong."""
