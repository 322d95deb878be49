"""How the ablation's tables name each method: ``LiLMaps*_GT``, ``Fusion3D_ENC``,
``LiLMaps^simple_Pretrained``, ... as plain text and as LaTeX. Baseline names come from the
baseline registry (:data:`lilmaps_cli.baselines.BASELINES`)."""

from __future__ import annotations

from ..baselines import BASELINES

INPUT_NAMES = {"gt": "GT", "sem": "SEM", "encoder": "ENC"}
UPDATE_MARKS = {"none": ("*", ""), "ema": ("", ""), "mean": ("", "mean"),
                "ema-printed": ("", "printed")}


def lilmaps_label(update: str, variant: str) -> tuple[str, str]:
    star, sup = UPDATE_MARKS.get(update, ("", update))
    sub = INPUT_NAMES[variant]
    if sup:
        return (f"LiLMaps{star}^{sup}_{sub}",
                f"LiLMaps{star}$^\\textrm{{{sup}}}_\\textrm{{{sub}}}$")
    return f"LiLMaps{star}_{sub}", f"LiLMaps{star}$_\\textrm{{{sub}}}$"


def baseline_label(kind: str, variant: str) -> tuple[str, str]:
    name = BASELINES.get(kind).label
    sub = INPUT_NAMES[variant]
    return f"{name}_{sub}", f"{name}$_\\textrm{{{sub}}}$"


def decoder_label(init: str) -> tuple[str, str]:
    sub = {"adaptive": "Adaptive", "pretrained": "Pretrained"}.get(init, f"Pretrained[{init}]")
    return f"LiLMaps^simple_{sub}", f"LiLMaps$^\\textrm{{simple}}_\\textrm{{{sub}}}$"
