"""Which of a results cell's recorded settings its measurement depends on.

A cell (``results/table/<task>/cells/<task>_s<seed>_<method>.json``) records the whole configuration it ran
under, and a row of the table is one configuration. A policy trained on the demonstrations alone (``bc``,
``noisebc``) reads none of the dynamics model's or the labels' settings, so a change there (the ``slack`` loss
of 0.2, a label filter) leaves its cells valid: comparisons of such cells skip those settings. Likewise only
``noisebc`` reads NoiseBC's noise scale, and ``ccil-unreg`` / ``ccil-selected`` read none of the row's Lipschitz
settings (they train without one, or with the bound's choice).

>>> comparable_settings("bc", {"bc.lr": 1e-3, "dynamics.lipschitz": "slack", "labels.epsilon": 0.1})
{'bc.lr': 0.001}
>>> comparable_settings("noisebc", {"bc.lr": 1e-3, "bc.noisebc_scale": 0.01, "labels.epsilon": 0.1})
{'bc.lr': 0.001, 'bc.noisebc_scale': 0.01}
>>> sorted(comparable_settings("ccil", {"bc.lr": 1e-3, "dynamics.lipschitz": "slack"}))
['bc.lr', 'dynamics.lipschitz']
"""

from __future__ import annotations

__all__ = ["LIPSCHITZ_SETTINGS", "MODEL_FREE_METHODS", "MODEL_SETTINGS", "NOISEBC_SETTINGS", "OWN_MODEL_METHODS",
           "comparable_settings"]

MODEL_FREE_METHODS = ("bc", "noisebc")  # trained on the demonstrations alone: no model, no labels
# settings only the model and its labels read (prefixes end with a dot)
MODEL_SETTINGS = ("dynamics.", "labels.", "online_label_ratio", "filter_ensemble", "filter_threshold",
                  "selection_file", "audit_rows", "clip_label_actions", "bound_label_states", "exclude_key")


NOISEBC_SETTINGS = ("bc.noisebc_scale", "bc.noisebc_mode")  # read by noisebc alone
# the row's Lipschitz option and its numbers: ccil-unreg trains without one, ccil-selected with the bound's choice
# (recorded by its selection_file)
LIPSCHITZ_SETTINGS = ("dynamics.lipschitz", "dynamics.L", "dynamics.lam", "dynamics.sigma", "dynamics.n_samples",
                      "dynamics.beta", "dynamics.slack_baseline", "dynamics.slack_weight", "dynamics.slack_hidden",
                      "dynamics.jacobian_rows")
OWN_MODEL_METHODS = ("ccil-unreg", "ccil-selected")


def comparable_settings(method: str | None, config: dict, *others: str | None) -> dict:
    """The settings of ``config`` that a cell of ``method`` depends on: a model-free method's leave out the model's
    and labels' settings, and every method but ``noisebc`` leaves out NoiseBC's own noise. With ``others``: the
    settings every one of these methods depends on (what two cells of different methods can be compared on)."""
    if others:
        return comparable_settings(others[0], comparable_settings(method, config), *others[1:])
    unused = ((MODEL_SETTINGS if method in MODEL_FREE_METHODS else ())
              + (LIPSCHITZ_SETTINGS if method in OWN_MODEL_METHODS else ())
              + (() if method == "noisebc" else NOISEBC_SETTINGS))
    return {k: v for k, v in config.items() if not any(k.startswith(p) if p.endswith(".") else k == p for p in unused)}
