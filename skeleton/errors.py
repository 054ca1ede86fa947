"""Error types of the skeleton file readers.

Every problem a reader finds in a file is raised as a :class:`SkeletonFileError` (a ``ValueError``) that
names the file and the 1-based line where it was found, so that a caller can catch one type for any bad
file and a user can open the file at the right place.
"""

from __future__ import annotations

from os import PathLike

__all__ = ["SkeletonFileError", "BVHError", "AcclaimError"]


class SkeletonFileError(ValueError):
    """A skeleton or motion file that cannot be read.

    Parameters
    ----------
    message
        What is wrong.
    path
        The file (or ``None`` for text not read from a file).
    line
        1-based line number where the problem was found (``None`` when it concerns the whole file).

    Attributes
    ----------
    path, line, reason
        The parts of the message, for programs that handle the error.
    """

    def __init__(self, message: str, path: str | PathLike[str] | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.reason = message
        where = self.path if self.path is not None else "<text>"
        if line is not None:
            where = f"{where}, line {line}"
        super().__init__(f"{where}: {message}")

    def __reduce__(self):  # keep the error picklable (multiprocessing, pytest-xdist)
        return (type(self), (self.reason, self.path, self.line))


class BVHError(SkeletonFileError):
    """A BVH file that cannot be read (bad hierarchy, bad MOTION block)."""


class AcclaimError(SkeletonFileError):
    """An Acclaim ASF skeleton or AMC motion file that cannot be read."""
