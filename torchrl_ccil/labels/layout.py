"""The label schema, defined once: keys, per-label fields, their dtypes, expert-row values, fates.

Every path that writes labels builds them from here: the solver output
(:func:`~torchrl_ccil.labels.label_tensors`), the offline TensorDicts
(:func:`~torchrl_ccil.labels.corrective_labels`, ``CCILAugment.generate`` /
``write_labels``), the sample-time batches ``[B, 1 + k]`` and the label cache.

A labelled row carries, beside ``observation``, ``action`` and ``("next", "observation")``:

- ``is_corrective`` (bool): ``False`` for an expert row, ``True`` for a label;
- under ``"ccil"``: the :data:`LABEL_FIELDS` and ``valid`` (bool, the mask ``BCLoss`` reads).

Examples:
    >>> fields = expert_fields(2, epsilon=0.5, device="cpu")
    >>> sorted(fields), fields["bound"].tolist()
    (['bound', 'converged', 'distance', 'iterations', 'residual', 'source_index', 'valid'], [0.5, 0.5])
    >>> FATES[FATE["rejected"]], NUM_FATES
    ('rejected', 8)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..data.transitions import CORRECTIVE_KEY

__all__ = [
    "CCIL_KEY",
    "CCIL_MASK_KEY",
    "CORRECTIVE_KEY",
    "FATE",
    "FATES",
    "LABEL_FIELDS",
    "NUM_FATES",
    "LabelField",
    "dtypes_of",
    "expert_fields",
    "label_field_names",
    "reject_unrepresentable",
]

CCIL_KEY = "ccil"
CCIL_MASK_KEY = (CCIL_KEY, "valid")

# Why a candidate label was or was not written, in :class:`~torchrl_ccil.labels.LabelCounts` order
# (after ``generated``); each candidate has exactly one fate, the first that applies.
FATES = ("accepted", "rejected", "unconverged", "nonfinite", "unusable", "discontinuous", "uncertain", "infeasible")
FATE = {name: code for code, name in enumerate(FATES)}
NUM_FATES = len(FATES)


@dataclass(frozen=True)
class LabelField:
    """One per-label diagnostic under ``"ccil"``: its dtype and the value an expert row carries.

    ``expert`` is a number, or ``"epsilon"`` (the model's fitted error: an expert row's bound),
    or ``"source"`` (the row's own storage index, or -1 where unknown). An ``optional`` field
    is present only where the model produces it (``disagreement``: ensembles).
    """

    name: str
    dtype: torch.dtype
    expert: float | int | bool | str
    doc: str
    optional: bool = False


LABEL_FIELDS: tuple[LabelField, ...] = (
    LabelField("distance", torch.float32, 0.0, "‖s_G − s_t‖: how far the label's state is from the expert's"),
    LabelField("residual", torch.float32, 0.0, "‖s_G + f(s_G, a) − s_target‖ (NaN when not computed)"),
    LabelField("bound", torch.float32, "epsilon", "Thm C.1 / C.2 bound on the label's error"),
    LabelField("converged", torch.bool, True, "the solver reached its tolerance"),
    LabelField("source_index", torch.int64, "source", "the storage row the label was made from (-1: a sampled row)"),
    LabelField("iterations", torch.int32, 0, "solver iterations"),
    LabelField("disagreement", torch.float32, 0.0,
               "an ensemble's spread at the label, normalized units (0 for expert rows: data, not a prediction)",
               optional=True),
)


def label_field_names(present=None) -> tuple[str, ...]:
    """The per-label field names; with ``present`` (names produced), the optional ones only if among them."""
    return tuple(f.name for f in LABEL_FIELDS if not f.optional or (present is not None and f.name in present))


def expert_fields(
    shape: int | tuple[int, ...], epsilon: float, device, source: torch.Tensor | None = None, present=None
) -> dict[str, torch.Tensor]:
    """The ``"ccil"`` fields of expert rows (plus ``valid=True``), each of ``shape``.

    ``source``: their storage indices (default -1, as for sampled rows). ``present``: the
    label fields produced beside them (the optional ones are included only if there).
    """
    names = label_field_names(present)
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    out = {}
    for f in LABEL_FIELDS:
        if f.name not in names:
            continue
        if f.expert == "source":
            out[f.name] = (torch.full(shape, -1, dtype=f.dtype, device=device) if source is None
                           else source.to(device=device, dtype=f.dtype).reshape(shape))
        else:
            value = float(epsilon) if f.expert == "epsilon" else f.expert
            out[f.name] = torch.full(shape, value, dtype=f.dtype, device=device)
    out["valid"] = torch.ones(shape, dtype=torch.bool, device=device)
    return out


def dtypes_of(td, keys) -> dict[str, torch.dtype]:
    """The buffer's dtypes for the label tensors ``observation``/``action``/``next_observation``."""
    present = set(td.keys(include_nested=True, leaves_only=True))
    pairs = (("observation", keys.observation), ("action", keys.action), ("next_observation", keys.next_observation))
    return {name: td.get(key).dtype for name, key in pairs if key in present}


def reject_unrepresentable(
    t: dict[str, torch.Tensor], dtypes: dict[str, torch.dtype], tally: torch.Tensor
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Labels whose values do not fit the buffer's dtypes are rejected, counted as ``nonfinite``.

    Labels are solved in float32; a float16/bfloat16 buffer gets them cast back, and a value
    past that range would become ``inf`` in a row marked valid. Float32 buffers (the usual
    case) pass through untouched. Both the sampling and the offline path call this.
    """
    fits = None
    for name, dtype in dtypes.items():
        if name not in t or dtype == t[name].dtype:
            continue
        ok = torch.isfinite(t[name].to(dtype)).flatten(1).all(-1)
        fits = ok if fits is None else fits & ok
    if fits is None:
        return t, tally
    lost = t["accepted"] & ~fits
    t = dict(t, accepted=t["accepted"] & fits,
             fate=torch.where(lost, torch.full_like(t["fate"], FATE["nonfinite"]), t["fate"]))
    shift = torch.zeros_like(tally)
    shift[FATE["accepted"]], shift[FATE["nonfinite"]] = -lost.sum(), lost.sum()
    return t, tally + shift
