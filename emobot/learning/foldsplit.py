"""The study's fold split (scikit-learn's ``StratifiedGroupKFold``), optionally in a helper.

Importing ``sklearn.model_selection`` takes seconds (it brings scipy and pandas), for a split
that then takes milliseconds. A study started from the CLI therefore runs the split in a
:class:`Splitter`: a helper process (``python -m emobot.learning.foldsplit``) started as the
CLI starts, which imports scikit-learn at once, while the parent imports its own modules and
reads the dataset and the workers' fork server imports torch, and then waits for its input on
stdin. The parent sends it the rows' reward signs and subject indices as JSON and reads back
the test rows of each fold. The helper runs the same :func:`split_indices` as the parent would,
so the folds are the same either way (tested).

The helper imports only numpy and scikit-learn (not emobot's other modules), and is not a
``multiprocessing`` child, which would import the parent's ``__main__`` again (the console
script, so the whole CLI). Only the standard library is imported at the top of this module.
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from collections.abc import Sequence
from typing import IO, Any

_ENCODING = "utf-8"


def split_indices(
    y: Sequence[int], groups: Sequence[int], n_splits: int, seed: int
) -> list[list[int]]:
    """The test rows of each fold: ``StratifiedGroupKFold(n_splits, shuffle, seed)`` on y."""
    import numpy as np
    from sklearn.model_selection import StratifiedGroupKFold

    splitter = StratifiedGroupKFold(n_splits=n_splits, shuffle=True, random_state=seed)
    with warnings.catch_warnings():
        # sklearn warns when a reward sign has fewer rows than folds; the split is still valid
        warnings.simplefilter("ignore", UserWarning)
        splits = list(splitter.split(np.zeros(len(y)), np.asarray(y), np.asarray(groups)))
    return [test.tolist() for _, test in splits]


class SplitError(RuntimeError):
    """The helper process failed (crashed, or answered with something that is not a split)."""


class Splitter:
    """A helper process that imports scikit-learn now and splits the folds once, later.

    Use it once (:meth:`split`), or :meth:`close` it unused; it is also a context manager.
    An error scikit-learn raises in the helper is raised again here as ``ValueError``, as
    :func:`split_indices` would raise it in this process.
    """

    def __init__(self) -> None:
        #: whether :meth:`split` was called
        self.used = False
        self._proc: subprocess.Popen[bytes] | None = subprocess.Popen(
            [sys.executable, "-m", "emobot.learning.foldsplit"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )

    def split(
        self, y: Sequence[int], groups: Sequence[int], n_splits: int, seed: int
    ) -> list[list[int]]:
        """The test rows of each fold, as :func:`split_indices` (the helper then exits).

        Raises:
            ValueError: scikit-learn refused the split.
            SplitError: the helper died or was used twice.
        """
        proc = self._proc
        if proc is None:
            raise SplitError("fold split helper: already used or closed")
        self._proc = None
        self.used = True
        request = {"y": [int(v) for v in y], "groups": [int(g) for g in groups],
                   "n_splits": int(n_splits), "seed": int(seed)}  # fmt: skip
        out, err = proc.communicate(json.dumps(request).encode(_ENCODING))
        tail = err.decode(_ENCODING, "replace")[-2000:]
        if proc.returncode != 0:
            raise SplitError(f"fold split helper exited with {proc.returncode}: {tail}")
        try:
            answer = json.loads(out)
        except ValueError:
            raise SplitError(f"fold split helper: not JSON on stdout: {out[:200]!r}") from None
        if "error" in answer:
            raise ValueError(answer["error"])
        return [[int(i) for i in fold] for fold in answer["test"]]

    def close(self) -> None:
        """Stop the helper if it was not used (idempotent)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        proc.kill()
        proc.communicate()

    def __enter__(self) -> Splitter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _serve(stdin: IO[bytes], stdout: IO[bytes]) -> None:
    import sklearn.model_selection  # noqa: F401  (now: the slow part, before the input)

    request = json.loads(stdin.read())
    try:
        test = split_indices(request["y"], request["groups"], request["n_splits"], request["seed"])
        answer: dict[str, Any] = {"test": test}
    except ValueError as err:
        answer = {"error": str(err)}
    stdout.write(json.dumps(answer).encode(_ENCODING))
    stdout.flush()


if __name__ == "__main__":
    _serve(sys.stdin.buffer, sys.stdout.buffer)
