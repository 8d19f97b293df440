"""The tile grid: how the pipeline splits a painting into units of work, storage and retry.

A tile is a rectangle of whole pixels. Tiles are ``T x T`` except along the bottom and right edges,
where they are cut short by the image border ("ragged" edges), so the grid covers any ``H x W``
exactly once whether or not ``T`` divides it. The pipeline writes one tile into one zarr chunk of
the same shape, which is what lets concurrent workers write without ever sharing a chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

from paintlight.errors import InputError


@dataclass(frozen=True)
class Tile:
    """One tile: rows ``r0:r1`` and columns ``c0:c1`` of the image, at grid position (row, col).

    Attributes
    ----------
    index : int
        Position in row-major grid order (0 .. n_tiles - 1); the order every executor reduces in.
    row, col : int
        Grid coordinates: the tile's zarr chunk index along the image's first two axes.
    r0, r1, c0, c1 : int
        Half-open pixel bounds.
    """

    index: int
    row: int
    col: int
    r0: int
    r1: int
    c0: int
    c1: int

    @property
    def key(self) -> str:
        """A stable name for files that belong to this tile (markers, partial states)."""
        return f"r{self.row:05d}c{self.col:05d}"

    @property
    def shape(self) -> tuple[int, int]:
        """(h, w) in pixels; smaller than (T, T) on the ragged edges."""
        return self.r1 - self.r0, self.c1 - self.c0

    @property
    def n_pixels(self) -> int:
        return (self.r1 - self.r0) * (self.c1 - self.c0)

    @property
    def slices(self) -> tuple[slice, slice]:
        """``(rows, cols)`` slices for indexing an ``(H, W, ...)`` array."""
        return slice(self.r0, self.r1), slice(self.c0, self.c1)


def tile_grid(height: int, width: int, tile: int) -> list[Tile]:
    """Split an ``height x width`` image into ``tile x tile`` tiles, row-major, edges cut short.

    Parameters
    ----------
    height, width : int
        Image size in pixels (at least 1 each).
    tile : int
        Tile edge in pixels (at least 1).

    Returns
    -------
    list of Tile
        ``ceil(height / tile) * ceil(width / tile)`` tiles that cover every pixel exactly once.

    Examples
    --------
    >>> [t.shape for t in tile_grid(70, 100, 32)][:4]
    [(32, 32), (32, 32), (32, 32), (32, 4)]
    >>> len(tile_grid(70, 100, 32))
    12
    """
    for name, value in (("height", height), ("width", width), ("tile", tile)):
        if int(value) != value or value < 1:
            raise InputError(f"{name} must be a positive integer, got {value!r}")
    height, width, tile = int(height), int(width), int(tile)
    tiles = []
    n_cols = -(-width // tile)
    for r in range(-(-height // tile)):
        for c in range(n_cols):
            tiles.append(
                Tile(
                    index=r * n_cols + c,
                    row=r,
                    col=c,
                    r0=r * tile,
                    r1=min((r + 1) * tile, height),
                    c0=c * tile,
                    c1=min((c + 1) * tile, width),
                )
            )
    return tiles


def reduction_tree(n: int) -> list[list[tuple[int, int]]]:
    """The fixed pairwise merge schedule for ``n`` partial results, level by level.

    Every executor merges partial states in exactly this order, so the serial run and the Dask run
    add the same floating-point numbers in the same order and agree bit for bit (merging is
    order-independent mathematically; fixing the order makes it so numerically too).

    Returns
    -------
    list of levels; each level lists ``(left, right)`` slot pairs: ``slot[left] = merge(slot[left],
    slot[right])``. After all levels, slot 0 holds the total. An odd slot out is carried up unchanged.

    Examples
    --------
    >>> reduction_tree(5)
    [[(0, 1), (2, 3)], [(0, 2)], [(0, 4)]]
    """
    levels = []
    step = 1
    while step < n:
        pairs = [(i, i + step) for i in range(0, n, 2 * step) if i + step < n]
        levels.append(pairs)
        step *= 2
    return levels


class TreeAccumulator:
    """Merge values as they arrive, in exactly the tree of :func:`reduction_tree`.

    A binary counter: value ``i`` is merged with the completed subtree to its left as long as one
    of equal size exists, so at most ``log2(n) + 1`` partial results are held. :meth:`result`
    merges the remaining subtrees right to left, which is how the level-by-level schedule carries
    an odd slot up. The serial executor uses this; the Dask executor submits the same tree.

    Examples
    --------
    >>> acc = TreeAccumulator(lambda a, b: f"({a}+{b})")
    >>> for v in "abcde":
    ...     acc.push(v)
    >>> acc.result()
    '(((a+b)+(c+d))+e)'
    """

    def __init__(self, merge):
        self.merge = merge
        self._stack: list[tuple[int, object]] = []  # (subtree size, value), sizes strictly decreasing

    def push(self, value) -> None:
        size = 1
        while self._stack and self._stack[-1][0] == size:
            left_size, left = self._stack.pop()
            value = self.merge(left, value)
            size += left_size
        self._stack.append((size, value))

    def result(self):
        if not self._stack:
            raise ValueError("nothing to reduce")
        _, value = self._stack.pop()
        while self._stack:
            _, left = self._stack.pop()
            value = self.merge(left, value)
        return value
