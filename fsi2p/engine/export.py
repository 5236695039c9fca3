"""``fsi2p export``: one self-contained weights file from a checkpoint or run folder, for sharing.

The output is ``model.safetensors`` alone (weights + the config JSON in its metadata, neighbour limits included),
without optimizer/scheduler/RNG state. ``--half`` stores floating-point tensors as fp16 (half the size); they are
cast back to the model's dtype on load, so ``fsi2p eval`` / ``register`` take the file as it is. This is how
``fsi2p/assets/demo.safetensors`` was made. Paths of the training machine are not kept (``data.root`` and
``train.init_checkpoint`` become null; the source is recorded by its last three path parts), and ``eval.*`` /
``model.matching.*`` / ``model.patches.stride`` overrides (for example a RANSAC threshold or a number of patch
correspondences chosen on the validation split) become the file's inference settings.

Given several checkpoints, the file holds their uniform average (a weight average along one run's trajectory, as in
stochastic weight averaging, Izmailov et al. 2018, or a "model soup" of fine-tunes, Wortsman et al. 2022). The
checkpoints must be of one model: the same tensors and shapes, equal integer tensors, the same ``model`` config;
the first one's config is kept. The model has no BatchNorm (GroupNorm / LayerNorm only), so nothing needs
re-estimating after averaging.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from fsi2p.errors import FsI2PError

if TYPE_CHECKING:
    import torch


def _source_name(weights: Path) -> str:
    """The last three path parts: where a file came from, without the training machine's paths."""
    return "/".join(weights.resolve().parts[-3:])


def average_states(named_states: Iterable[tuple[str, dict[str, torch.Tensor]]]) -> dict[str, torch.Tensor]:
    """Uniform average of state dicts of one model, given as (name, state) pairs (accumulated in float64 one state
    at a time, so only the sum and the current state are in memory; cast back to the first's dtypes).

    Integer tensors (counters) must be equal in all of them. Raises :class:`FsI2PError` naming the first state that
    differs in its tensor names, a shape or an integer tensor.
    """
    import torch

    states = iter(named_states)
    first_name, first = next(states)
    total = {k: v.double() if v.is_floating_point() else v for k, v in first.items()}
    n = 1
    for name, state in states:
        if set(state) != set(first):
            raise FsI2PError(f"{name}: other tensors than {first_name} (not the same model)")
        for k, v in state.items():
            if v.shape != first[k].shape:
                raise FsI2PError(f"{name}: {k} has shape {tuple(v.shape)}, {first_name} {tuple(first[k].shape)}")
            if v.is_floating_point():
                total[k] = total[k] + v.double()
            elif not torch.equal(v, first[k]):
                raise FsI2PError(f"{name}: integer tensor {k} differs from {first_name}'s")
        n += 1
    return {k: (v / n).to(first[k].dtype) if first[k].is_floating_point() else v for k, v in total.items()}


def export_weights(src: str | os.PathLike | list[str | os.PathLike], dst: str | os.PathLike, half: bool = False,
                   overrides: list[str] | tuple[str, ...] = ()) -> Path:
    """Write ``src``'s weights and config to ``dst`` (floating tensors as fp16 when ``half``; inference-only
    overrides, :func:`fsi2p.config.is_inference_key`, applied); several sources are averaged
    (:func:`average_states`). Returns ``dst``."""
    from fsi2p.config import apply_overrides, is_inference_key
    from fsi2p.engine import checkpoint as ckpt
    from fsi2p.engine.checkpoint import find_weights

    bad = [o for o in overrides if not is_inference_key(o.split("=", 1)[0].strip())]
    if bad:
        raise FsI2PError(f"export takes eval.*, model.matching.* and model.patches.stride overrides only, got "
                         f"{', '.join(bad)}")
    sources = list(src) if isinstance(src, (list, tuple)) else [src]
    files = [find_weights(s) for s in sources]
    state, cfg = ckpt.load_weights(files[0])
    meta = {"exported_from": _source_name(files[0])}
    if len(files) > 1:
        def others() -> Iterator[tuple[str, dict[str, torch.Tensor]]]:
            for f in files[1:]:  # loaded one at a time: the average holds one state beside its sum
                other, other_cfg = ckpt.load_weights(f)
                if other_cfg.model != cfg.model:
                    raise FsI2PError(f"{f}: another model config than {files[0]}; only one model's checkpoints "
                                     "average")
                yield str(f), other

        state = average_states(itertools.chain([(str(files[0]), state)], others()))
        meta["averaged"] = f"uniform mean of {len(files)}: " + ", ".join(_source_name(f) for f in files)
    cfg = apply_overrides(cfg, ["data.root=null", "train.init_checkpoint=null", *overrides])
    if half:
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    meta["dtype"] = "float16" if half else "as trained"
    return ckpt.save_weights(dst, state, cfg, extra=meta)
