"""Arrays that grow in amortised O(1) per appended row: what a live index keeps its additions in, so an
addition costs the same at 100 images as at 100,000 and a query reads them as one contiguous array."""

from __future__ import annotations

import numpy as np


class Grow:
    """Rows of one shape and dtype in one buffer that doubles when full; `view` is the filled part (no
    copy: valid until the next append, which may move the buffer)."""

    def __init__(self, row_shape: tuple = (), dtype=np.float32, init: np.ndarray | None = None):
        init = np.zeros((0, *row_shape), dtype) if init is None else np.asarray(init, dtype)
        self._buf = np.empty((max(16, 2 * len(init)), *init.shape[1:]), dtype)
        self._buf[: len(init)] = init
        self.n = len(init)

    def __len__(self) -> int:
        return self.n

    def _reserve(self, extra: int) -> None:
        if self.n + extra > len(self._buf):
            buf = np.empty((max(2 * len(self._buf), self.n + extra), *self._buf.shape[1:]), self._buf.dtype)
            buf[: self.n] = self._buf[: self.n]
            self._buf = buf

    def append(self, row) -> None:
        self._reserve(1)
        self._buf[self.n] = row
        self.n += 1

    def extend(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, self._buf.dtype)
        self._reserve(len(rows))
        self._buf[self.n : self.n + len(rows)] = rows
        self.n += len(rows)

    def view(self) -> np.ndarray:
        return self._buf[: self.n]


POSTING = np.dtype([("row", np.int32), ("w", np.float32)])


class SparseRows:
    """Sparse rows (unique column ids, weights): the live additions' BoVW tf-idf vectors. Kept twice,
    both grown in amortised O(1) per entry: by row (three contiguous arrays, CSR-style: a row back) and
    by column (an inverted file: per word, the rows holding it and their weights). `scores` walks only
    the query's words' posting lists, as the version's inverted file does, so its cost follows the
    query's words, not the number of additions."""

    def __init__(self, columns: int):
        self.columns = columns
        self.ptr = Grow((), np.int64, np.zeros(1, np.int64))
        self.cols = Grow((), np.int32)
        self.vals = Grow((), np.float32)
        self.postings: dict[int, Grow] = {}

    @classmethod
    def of(cls, rows, columns: int) -> SparseRows:
        """The rows [(cols, vals), ...] in one matrix of `columns` columns."""
        out = cls(columns)
        for cols, vals in rows:
            out.append(cols, vals)
        return out

    def __len__(self) -> int:
        return len(self.ptr) - 1

    def __bool__(self) -> bool:
        return len(self) > 0

    def append(self, cols: np.ndarray, vals: np.ndarray) -> None:
        j = len(self)
        self.cols.extend(cols)
        self.vals.extend(vals)
        self.ptr.append(len(self.cols))
        for c, v in zip(np.asarray(cols).tolist(), np.asarray(vals).tolist()):
            posting = self.postings.get(c)
            if posting is None:
                posting = self.postings[c] = Grow((), POSTING)
            posting.append((j, v))

    def __getitem__(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.ptr.view()[j : j + 2]
        return self.cols.view()[a:b], self.vals.view()[a:b]

    def __iter__(self):
        return (self[j] for j in range(len(self)))

    def scores(self, cols: np.ndarray, vals: np.ndarray) -> np.ndarray:
        """[rows] float32 dot products with the sparse query (cols, vals)."""
        lists, weights = [], []
        for c, v in zip(np.asarray(cols).tolist(), np.asarray(vals).tolist()):
            posting = self.postings.get(c)
            if posting is not None:
                lists.append(posting.view())
                weights.append(v)
        if not lists:
            return np.zeros(len(self), np.float32)
        hits = np.concatenate(lists)
        q = np.repeat(np.asarray(weights, np.float32), [len(x) for x in lists])
        return np.bincount(hits["row"], hits["w"] * q, minlength=len(self)).astype(np.float32)
