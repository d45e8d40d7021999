"""The one exception type for bad input files (images, cube maps, glTF).

It lives in ``materials`` (the lowest layer) because the plugins raise it when they
read their files (the ``cubemap`` emitter reads its faces) and the scene builders
above raise it too; ``scenes.errors`` and ``scenes.AssetError`` re-export it, so
one ``except AssetError`` catches both.
"""


class AssetError(ValueError):
    """A file given to pbrfit cannot be used; the message names the file and the problem."""

    def __init__(self, path, problem: str):
        self.path = str(path) if path is not None else None
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)
