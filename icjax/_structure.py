"""The combinatorial structure of a controller: what discovery finds and assembly reads.

A `Structure` holds, as plain int/bool arrays, the rows and vertices of each invariant set
(`SetStructure`), the facets and cells of each interpolation pair (`PairStructure`) and the
candidate active sets of the safety filter (`FilterStructure`). It is ordinary pytree data
(no static fields), so controllers with different structures but equal array sizes share
one trace, and structures padded to common sizes stack along a leading axis.

Pair ``i`` interpolates between sets ``i`` (outer) and ``i + 1`` (inner); its vertex indices
are *stacked*: ``0 .. V_i - 1`` for set ``i``, then set ``i + 1``'s.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import numpy as np

from ._safety import FilterStructure
from ._sets import SetStructure
from .pairs._protocol import pad_leading as _pad

__all__ = ["Structure", "structure_changed"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Structure:
    """Sets (outer to inner), the pairs between neighbours, and the filter (None if unsafe)."""

    sets: tuple
    pairs: tuple
    filter: Optional[FilterStructure] = None

    # ------------------------------------------------------------------ sizes and padding
    def sizes(self) -> dict:
        """The array sizes of this structure (what `pad` can grow)."""
        out = {}
        for i, s in enumerate(self.sets):
            out[f"set{i}.rows"] = int(np.shape(s.base)[0])
            out[f"set{i}.vertices"] = int(np.shape(s.vertex_rows)[0])
        for i, p in enumerate(self.pairs):  # a `PairPlan` names its own sizes
            out.update({f"pair{i}.{name}": size for name, size in p.sizes().items()})
        if self.filter is not None:
            out["filter.candidates"] = int(np.shape(self.filter.cand_rows)[0])
        return out

    def pad(self, sizes: dict) -> "Structure":
        """The same structure with its arrays padded (inert entries, ``valid`` False) to ``sizes``."""
        sizes = {**self.sizes(), **sizes}
        sets = []
        for i, s in enumerate(self.sets):
            p, v = sizes[f"set{i}.rows"], sizes[f"set{i}.vertices"]
            sets.append(
                SetStructure(
                    base=_pad(s.base, (p,), 0),
                    power=_pad(s.power, (p,), 0),
                    valid=_pad(s.valid, (p,), False),
                    vertex_rows=_pad(s.vertex_rows, (v,), 0),
                    vertex_valid=_pad(s.vertex_valid, (v,), False),
                    iterations=np.asarray(s.iterations),
                    shrink=np.asarray(s.shrink),
                )
            )
        pairs = []
        for i, ps in enumerate(self.pairs):
            old, new = np.shape(self.sets[i].vertex_rows)[0], sizes[f"set{i}.vertices"]

            def restack(idx, old=old, new=new):  # indices of the inner set's vertices move up with the outer padding
                idx = np.asarray(idx)
                return np.where(idx >= old, idx + (new - old), idx).astype(np.int32)

            pairs.append(ps.pad({name: sizes[f"pair{i}.{name}"] for name in ps.sizes()}, restack))
        f = self.filter
        if f is not None:
            T = sizes["filter.candidates"]
            f = FilterStructure(cand_rows=_pad(f.cand_rows, (T,), 0), cand_mask=_pad(f.cand_mask, (T,), False))
        return Structure(sets=tuple(sets), pairs=tuple(pairs), filter=f)

    # ------------------------------------------------------------------ canonical key
    def key(self, n_input_rows: int):
        """A hashable key of the structure that ignores the order of rows, vertices, facets and
        cells (which the law does not depend on) and padding. Rows are named by ``(base row,
        power)``, vertices by the names of their rows, facets by the names of their vertices
        and cells; ``n_input_rows`` rows of ``U`` lead the filter's rows."""
        row_names, vertex_names, sets = [], [], []
        for s in self.sets:
            valid = np.asarray(s.valid)
            rows = [(int(b), int(t)) for b, t in zip(np.asarray(s.base), np.asarray(s.power))]
            verts = [
                frozenset(rows[r] for r in vr) for vr, ok in zip(np.asarray(s.vertex_rows), np.asarray(s.vertex_valid)) if ok
            ]
            row_names.append(rows)
            vertex_names.append(verts)
            sets.append((frozenset(r for r, ok in zip(rows, valid) if ok), bool(np.asarray(s.shrink))))
        pairs = []
        for i, ps in enumerate(self.pairs):
            names = vertex_names[i] + vertex_names[i + 1]  # unpadded vertex names, stacked
            n_outer = np.shape(self.sets[i].vertex_rows)[0]
            real = np.flatnonzero(np.asarray(self.sets[i].vertex_valid)).tolist()
            real += (n_outer + np.flatnonzero(np.asarray(self.sets[i + 1].vertex_valid))).tolist()
            pairs.append(ps.key(dict(zip(real, names)).__getitem__))
        filt = None
        if self.filter is not None:
            labels = [("U", i) for i in range(n_input_rows)] + row_names[0]
            filt = frozenset(
                frozenset(labels[r] for r, ok in zip(rows, mask) if ok)
                for rows, mask in zip(np.asarray(self.filter.cand_rows), np.asarray(self.filter.cand_mask))
                if mask.any()
            )
        return (tuple(sets), tuple(pairs), filt)


def structure_changed(old, new) -> bool:
    """True if controller ``new`` (typically a fresh design at new weights) has a different
    combinatorial structure than ``old`` (order and padding aside): ``redesign(old, ...)`` at
    ``new``'s weights would then not reproduce ``new``. Cheap (no LP, no Qhull).
    `icjax.decoupled` controllers compare part by part.

    Examples
    --------
    >>> p = icjax.paper_problem()
    >>> ic = icjax.design_ic(p)
    >>> Qv, Rv = icjax.PAPER_WEIGHTS["low"]
    >>> icjax.structure_changed(ic, icjax.design_ic(p, low=(Qv, 1.05 * Rv)))
    False
    >>> icjax.structure_changed(ic, icjax.design_ic(p, low=(100 * Qv, Rv)))
    True
    """
    if type(old) is not type(new):
        return True
    if hasattr(old, "parts"):  # a DecoupledController (not imported here: it imports this module)
        return len(old.parts) != len(new.parts) or any(structure_changed(a, b) for a, b in zip(old.parts, new.parts))
    rows = np.shape(old.U.F)[0]
    return old.structure.key(rows) != new.structure.key(rows)
