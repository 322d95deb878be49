"""MaskCLIP: dense CLIP features from the RGB image with an open_clip ViT
(``--encoder maskclip:ARCH:WEIGHTS[,short_side=N,device=D]``).

MaskCLIP (Zhou et al., ECCV 2022) reads CLIP's image encoder densely without training:
in the last transformer block the query-key attention is skipped and each patch token
keeps its own *value* embedding, which goes through the attention's output projection,
``ln_post`` and ``proj`` -- the path CLIP's class token takes to the joint space. Each patch
thus gets a D-dim feature comparable with CLIP text embeddings.

Input: the image resized so that its short side is ``short_side`` pixels (default: twice
the model's training size) and both sides are multiples of the patch size, normalised with
the model's mean/std. The positional embedding is interpolated (bicubic) to that patch
grid, so non-square inputs work. Output: ``(H / patch, W / patch, D)`` unit features.

Weights follow the rules of :mod:`lilmaps_cli.encoders.offline` (a checkpoint file, a
cached pretrained tag, or a clear error when offline). The dataset's label embeddings must
come from the matching CLIP text tower (``--text-encoder openclip:ARCH:WEIGHTS`` or a table
of the same model), or the features cannot be compared with them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..datasets.store import Dataset, Frame
from ..device import resolve_device
from ..errors import InputFormatError, LilmapsError
from ..options import options_to_config, parse_options
from .offline import (
    OPENAI_MEAN,
    OPENAI_STD,
    create_openclip_model,
    import_open_clip,
    resolve_openclip_weights,
)


@dataclass
class MaskClipConfig:
    """Options after the weights: ``maskclip:ARCH:WEIGHTS,short_side=448,device=cuda``."""

    short_side: int = 0  # pixels; 0 = twice the model's image size
    device: str = "auto"  # "auto" = cuda if available, else cpu


def _pair(x: Any) -> tuple[int, int]:
    if isinstance(x, (tuple, list)):
        return int(x[0]), int(x[1])
    return int(x), int(x)


def check_vit(visual: Any, what: str) -> None:
    """Raise unless ``visual`` is an open_clip-style ViT MaskCLIP can read densely."""
    need = ("conv1", "class_embedding", "positional_embedding", "ln_pre", "transformer",
            "ln_post")
    missing = [a for a in need if not hasattr(visual, a)]
    if missing:
        raise LilmapsError(f"{what}: MaskCLIP needs an open_clip ViT image tower "
                           f"(this one lacks {', '.join(missing)}); pick a ViT-* arch")
    if getattr(visual, "attn_pool", None) is not None:
        raise LilmapsError(f"{what}: ViTs with attentional pooling (CoCa) are not supported")
    attn = visual.transformer.resblocks[-1].attn
    if (getattr(attn, "in_proj_weight", None) is None
            and getattr(attn, "v_proj_weight", None) is None):
        raise LilmapsError(f"{what}: the last block's attention has no value projection")


def interpolate_pos_embed(pos: Any, grid: tuple[int, int], new_grid: tuple[int, int]) -> Any:
    """Positional embedding ``(1 + g0*g1, C)`` (class token first) resampled to a patch
    grid ``new_grid`` (bicubic); unchanged when the grids agree."""
    import torch
    import torch.nn.functional as F

    if tuple(grid) == tuple(new_grid):
        return pos
    cls, patches = pos[:1], pos[1:]
    c = patches.shape[-1]
    img = patches.reshape(1, grid[0], grid[1], c).permute(0, 3, 1, 2)
    img = F.interpolate(img.float(), size=new_grid, mode="bicubic", align_corners=False)
    return torch.cat([cls, img.permute(0, 2, 3, 1).reshape(-1, c).to(pos.dtype)], dim=0)


def input_size(height: int, width: int, short_side: int, patch: tuple[int, int]
               ) -> tuple[int, int]:
    """Model input (h, w): short side ``short_side``, aspect kept, multiples of the patch."""
    scale = short_side / min(height, width)
    h = max(patch[0], round(height * scale / patch[0]) * patch[0])
    w = max(patch[1], round(width * scale / patch[1]) * patch[1])
    return int(h), int(w)


def blocks_batch_first(visual: Any) -> bool:
    """Whether ``visual``'s transformer blocks take ``(B, L, C)`` (else ``(L, B, C)``):
    the transformer's own ``batch_first`` where it has one (open_clip 2.2x), else that of
    ``nn.MultiheadAttention`` blocks (older open_clip: sequence-first); open_clip's own
    ``Attention`` (3.x and later) is always batch-first."""
    import torch

    flag = getattr(visual.transformer, "batch_first", None)
    if flag is not None:
        return bool(flag)
    attn = visual.transformer.resblocks[0].attn
    if isinstance(attn, torch.nn.MultiheadAttention):
        return bool(attn.batch_first)
    return True


def tokens_before_last_block(visual: Any, image: Any) -> tuple[Any, tuple[int, int]]:
    """The ViT's tokens ``(B, 1 + gh*gw, C)`` (class token first) after every block but the
    last, for a normalised image batch ``(B, 3, H, W)`` whose sides are multiples of the
    patch size; and the patch grid ``(gh, gw)``."""
    import torch

    patch = _pair(getattr(visual, "patch_size", visual.conv1.kernel_size))
    grid = _pair(getattr(visual, "grid_size", None) or
                 int(round((visual.positional_embedding.shape[0] - 1) ** 0.5)))
    b, _, h, w = image.shape
    gh, gw = h // patch[0], w // patch[1]
    x = visual.conv1(image.to(visual.conv1.weight.dtype))  # (B, C, gh, gw)
    x = x.reshape(b, x.shape[1], -1).permute(0, 2, 1)  # (B, gh*gw, C), row-major patches
    cls = visual.class_embedding.to(x.dtype).reshape(1, 1, -1).expand(b, 1, -1)
    x = torch.cat([cls, x], dim=1)
    x = x + interpolate_pos_embed(visual.positional_embedding, grid, (gh, gw)).to(x.dtype)
    x = visual.ln_pre(x)
    batch_first = blocks_batch_first(visual)
    if not batch_first:
        x = x.transpose(0, 1)
    for blk in visual.transformer.resblocks[:-1]:
        x = blk(x)
    if not batch_first:
        x = x.transpose(0, 1)
    return x, (gh, gw)


def _value_path(attn: Any, y: Any) -> Any:
    """The last block's attention with the query-key weighting skipped: each token's value
    projection, per-head scale and inner norm where the attention has them, output
    projection."""
    import torch.nn.functional as F

    c = y.shape[-1]
    weight = attn.in_proj_weight[2 * c:] if getattr(attn, "in_proj_weight", None) is not None \
        else attn.v_proj_weight
    bias = None if attn.in_proj_bias is None else attn.in_proj_bias[2 * c:]
    v = F.linear(y, weight, bias)
    head_scale = getattr(attn, "head_scale", None)
    if head_scale is not None:
        heads = int(attn.num_heads)
        b, n, _ = v.shape
        v = (v.reshape(b, n, heads, c // heads) * head_scale.reshape(1, 1, heads, 1)
             ).reshape(b, n, c)
    inner = getattr(attn, "ln_inner", None)
    if inner is not None:
        v = inner(v)
    return attn.out_proj(v)


def dense_clip_features(visual: Any, image: Any) -> Any:
    """MaskCLIP features of a normalised image batch ``(B, 3, H, W)`` whose sides are
    multiples of the patch size: ``(B, H/p, W/p, D)`` torch tensor, not yet normalised;
    feature ``[b, i, j]`` belongs to the patch of rows ``i*p..(i+1)*p`` and columns
    ``j*p..(j+1)*p`` of the input."""
    x, (gh, gw) = tokens_before_last_block(visual, image)
    last = visual.transformer.resblocks[-1]
    v = _value_path(last.attn, last.ln_1(x))
    for post in ("ln_attn", "ls_1"):  # what the block applies to its attention output
        if hasattr(last, post):
            v = getattr(last, post)(v)
    tokens = visual.ln_post(v[:, 1:])
    proj = getattr(visual, "proj", None)
    if proj is not None:
        tokens = tokens @ proj
    return tokens.reshape(x.shape[0], gh, gw, -1)


class MaskClipEncoder:
    """Per-pixel encoder: MaskCLIP features of the frame's RGB image."""

    def __init__(self, visual: Any, *, name: str, mean=OPENAI_MEAN, std=OPENAI_STD,
                 short_side: int = 0, device: str = "cpu") -> None:
        import torch

        check_vit(visual, name)
        self.visual = visual.eval().to(device)
        self.name = name
        self.device = device
        self.patch = _pair(getattr(visual, "patch_size", visual.conv1.kernel_size))
        image_size = _pair(getattr(visual, "image_size", 224))
        self.short_side = int(short_side) or 2 * min(image_size)
        self._mean = torch.tensor(mean, dtype=torch.float32, device=device).view(1, 3, 1, 1)
        self._std = torch.tensor(std, dtype=torch.float32, device=device).view(1, 3, 1, 1)
        self.dim = int(visual.proj.shape[1]) if getattr(visual, "proj", None) is not None \
            else int(visual.ln_post.normalized_shape[0])

    def preprocess(self, rgb: np.ndarray) -> Any:
        import torch
        import torch.nn.functional as F

        h, w = rgb.shape[:2]
        size = input_size(h, w, self.short_side, self.patch)
        img = torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device)
        img = img.permute(2, 0, 1)[None].float() / 255.0
        img = F.interpolate(img, size=size, mode="bicubic", align_corners=False,
                            antialias=True).clamp_(0.0, 1.0)
        return (img - self._mean) / self._std

    def encode(self, frame: Frame) -> np.ndarray:
        return self.encode_batch([frame])[0]

    def encode_batch(self, frames: list[Frame]) -> list[np.ndarray]:
        """Features of several frames of one size in one forward pass (what ``lilmaps
        encode --batch-size`` uses on a GPU); the same as encoding them one by one."""
        import torch

        for frame in frames:
            if frame.rgb is None:
                raise InputFormatError("the maskclip encoder needs RGB images; this dataset "
                                       "has none (prepare it with RGB)", frame=frame.index,
                                       field="frames/rgb")
        with torch.no_grad():
            images = torch.cat([self.preprocess(fr.rgb) for fr in frames])
            feats = dense_clip_features(self.visual, images)
            feats = torch.nn.functional.normalize(feats.float(), dim=-1)
        out = feats.cpu().numpy().astype(np.float32)
        return [out[i] for i in range(len(frames))]


def make_maskclip_encoder(arch: str, weights: str, dataset: Dataset | None,
                          cfg: MaskClipConfig | None = None) -> MaskClipEncoder:
    """``maskclip:ARCH:WEIGHTS``: load the open_clip model and check that its feature size
    matches the dataset's label embeddings."""
    cfg = cfg or MaskClipConfig()
    spec = f"maskclip:{arch}:{weights}"
    open_clip = import_open_clip(spec)
    resolved = resolve_openclip_weights(open_clip, arch, weights, spec=spec)
    device = str(resolve_device(cfg.device))
    model = create_openclip_model(open_clip, resolved, device)
    enc = MaskClipEncoder(model.visual, name=spec, mean=resolved.mean, std=resolved.std,
                          short_side=cfg.short_side, device=device)
    if dataset is not None and dataset.embedding_dim != enc.dim:
        raise LilmapsError(f"{spec} gives {enc.dim}-D features but the dataset's label "
                           f"embeddings are {dataset.embedding_dim}-D (text encoder "
                           f"{dataset.text_encoder!r}); prepare the dataset with "
                           f"--text-encoder openclip:{arch}:{weights} or a table of that model",
                           path=dataset.path)
    return enc


def from_spec(rest: str, spec: str, dataset: Dataset | None, seed: int = 0) -> MaskClipEncoder:
    """``maskclip:ARCH:WEIGHTS[,key=value,...]`` (the keys are :class:`MaskClipConfig`'s
    fields; ``seed`` is unused: the model is deterministic)."""
    arch, _, weights_opts = rest.partition(":")
    weights, _, opts = weights_opts.partition(",")
    if not arch or not weights:
        raise LilmapsError(f"encoder {spec!r}: expected maskclip:ARCH:WEIGHTS, "
                           "e.g. maskclip:ViT-B-16:openai")
    cfg = options_to_config(MaskClipConfig, parse_options(opts, spec), spec)
    return make_maskclip_encoder(arch, weights, dataset, cfg)
