"""Where open_clip weights come from, decided before open_clip is asked to load them.

``openclip:ARCH:WEIGHTS`` (text) and ``maskclip:ARCH:WEIGHTS`` (pixels) share this module.
WEIGHTS is one of

- a local checkpoint file (``.pt``, ``.pth``, ``.bin``, ``.safetensors``): handed to open_clip
  as is. For OpenAI checkpoints pick the ``-quickgelu`` architecture (``ViT-B-32-quickgelu``);
- an open_clip pretrained tag (``openai``, ``laion2b_s34b_b79k``, ...): open_clip's pretrained
  table names a Hugging Face hub file and/or a URL. If that file is already in the local
  cache (the Hugging Face hub cache, or open_clip's URL cache ``~/.cache/clip``) it is used
  without touching the network. If it is not cached and the machine is offline we fail at
  once with a message saying how to get the weights: open_clip itself would otherwise sit
  in network retries;
- ``random``: randomly initialised weights (plumbing tests only; the features mean nothing).

"Offline" is ``HF_HUB_OFFLINE``/``LILMAPS_OFFLINE`` set to a true value, or a TCP connection
to the download host that does not open within about a second (run in a daemon thread so
that a slow DNS lookup cannot stall us either).
"""

from __future__ import annotations

import os
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any
from urllib.parse import urlparse

from ..errors import DependencyError, LilmapsError

OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)
HF_DEFAULT_ENDPOINT = "https://huggingface.co"
HF_WEIGHT_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
CHECKPOINT_SUFFIXES = (".pt", ".pth", ".bin", ".safetensors", ".ckpt")
INSTALL_HINT = "pip install 'lilmaps-cli[clip]'"
RANDOM_WEIGHTS = "random"


def env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def offline_by_env() -> bool:
    return env_flag("HF_HUB_OFFLINE") or env_flag("LILMAPS_OFFLINE")


def host_reachable(host: str, port: int = 443, timeout: float = 1.0) -> bool:
    """True if a TCP connection to ``host:port`` opens within ``timeout`` seconds (DNS
    included: the attempt runs in a daemon thread that we stop waiting for)."""
    result: list[bool] = []

    def attempt() -> None:
        try:
            with socket.create_connection((host, port), timeout=timeout):
                result.append(True)
        except OSError:
            result.append(False)

    worker = threading.Thread(target=attempt, daemon=True)
    worker.start()
    worker.join(timeout + 0.25)
    return bool(result and result[0])


def is_offline(urls: list[str], timeout: float = 1.0) -> bool:
    """Offline by environment, or none of the hosts of ``urls`` answers quickly."""
    if offline_by_env():
        return True
    for url in urls:
        parsed = urlparse(url if "://" in url else f"https://{url}")
        if not parsed.hostname:
            continue
        port = parsed.port or (80 if parsed.scheme == "http" else 443)
        if host_reachable(parsed.hostname, port, timeout):
            return False
    return True


def hf_endpoint() -> str:
    return os.environ.get("HF_ENDPOINT", "").strip() or HF_DEFAULT_ENDPOINT


def hf_cache_dir() -> Path:
    """The Hugging Face hub cache, read from the environment now (not at import time)."""
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        if os.environ.get(var):
            return Path(os.environ[var]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "huggingface" / "hub"


def clip_url_cache_dir() -> Path:
    """open_clip's default cache for weights downloaded from a plain URL."""
    return Path.home() / ".cache" / "clip"


def find_in_hf_cache(repo_id: str, filename: str, cache_dir: Path | None = None) -> Path | None:
    """Path of ``filename`` of hub repo ``repo_id`` in the local cache, or None."""
    cache = cache_dir or hf_cache_dir()
    try:
        from huggingface_hub import try_to_load_from_cache

        found = try_to_load_from_cache(repo_id, filename, cache_dir=str(cache))
        if isinstance(found, str) and Path(found).is_file():
            return Path(found)
    except ImportError:
        pass
    repo_dir = cache / ("models--" + repo_id.replace("/", "--"))
    hits = sorted((repo_dir / "snapshots").glob(f"*/{filename}"))
    return next((h for h in hits if h.is_file()), None)


@dataclass
class OpenClipWeights:
    """What to hand to ``open_clip.create_model*`` for one ``ARCH:WEIGHTS`` pair."""

    arch: str
    weights: str  # as the user wrote it
    pretrained: str | None  # a file path, an open_clip tag, or None (random init)
    force_quick_gelu: bool = False  # the weights were trained with QuickGELU (OpenAI's)
    mean: tuple[float, float, float] = OPENAI_MEAN
    std: tuple[float, float, float] = OPENAI_STD
    origin: str = ""  # "file", "cache", "download", "random"


def import_open_clip(spec: str) -> ModuleType:
    """Import open_clip or raise a DependencyError with the install hint."""
    try:
        import open_clip
    except Exception as e:  # ImportError, or a torchvision that does not match torch
        raise DependencyError(
            f"{spec}: open_clip_torch is not usable here ({type(e).__name__}: {e}); "
            f"install it with {INSTALL_HINT}") from e
    return open_clip


def looks_like_path(weights: str) -> bool:
    return (os.sep in weights or "/" in weights or weights.startswith(".")
            or weights.lower().endswith(CHECKPOINT_SUFFIXES))


def resolve_openclip_weights(open_clip: Any, arch: str, weights: str, *, spec: str,
                             net_timeout: float = 1.0) -> OpenClipWeights:
    """Decide how open_clip should load ``arch`` with ``weights`` (see the module doc).

    Never downloads; raises :class:`DependencyError` at once when a tag's weights are not
    cached and the machine is offline, :class:`LilmapsError` for an unknown arch or tag or
    a missing checkpoint file.
    """
    known = list(open_clip.list_models())
    if arch not in known:
        close = [m for m in known if arch.lower() in m.lower()][:8]
        raise LilmapsError(f"{spec}: unknown open_clip architecture {arch!r}"
                           + (f" (close: {', '.join(close)})" if close else ""))
    if weights == RANDOM_WEIGHTS:
        return OpenClipWeights(arch, weights, None, origin="random")
    if looks_like_path(weights) or Path(weights).expanduser().is_file():
        path = Path(weights).expanduser()
        if not path.is_file():
            raise LilmapsError(f"{spec}: checkpoint file not found", path=path)
        return OpenClipWeights(arch, weights, str(path.resolve()), origin="file")

    cfg: dict[str, Any] = dict(open_clip.get_pretrained_cfg(arch, weights) or {})
    if not cfg:
        tags = list(open_clip.list_pretrained_tags_by_model(arch))
        raise LilmapsError(f"{spec}: {weights!r} is neither a checkpoint file nor a pretrained "
                           f"tag of {arch} (tags: {', '.join(tags) or 'none'})")
    mean = tuple(cfg.get("mean") or OPENAI_MEAN)
    std = tuple(cfg.get("std") or OPENAI_STD)
    quick_gelu = bool(cfg.get("quick_gelu", False))
    hf_hub, url = str(cfg.get("hf_hub") or ""), str(cfg.get("url") or "")

    where: list[str] = []
    if hf_hub:
        # open_clip's convention: "org/name/" means the default file names, "org/name/file"
        repo_id, filename = os.path.split(hf_hub)
        names = [filename] if filename else list(HF_WEIGHT_FILES)
        if filename.endswith(".bin"):
            names.insert(0, filename[:-4] + ".safetensors")
        for name in names:
            hit = find_in_hf_cache(repo_id, name)
            if hit is not None:
                return OpenClipWeights(arch, weights, str(hit), quick_gelu, mean, std, "cache")
        where.append(f"hub {repo_id} in {hf_cache_dir()}")
    if url:
        target = clip_url_cache_dir() / os.path.basename(urlparse(url).path)
        if target.is_file():
            # open_clip finds this file itself (and checks its hash) without the network
            return OpenClipWeights(arch, weights, weights, quick_gelu, mean, std, "cache")
        where.append(str(target))

    probe = ([hf_endpoint()] if hf_hub else []) + ([url] if url else [])
    if is_offline(probe, timeout=net_timeout):
        raise DependencyError(
            f"{spec}: weights not cached and no network; download them on a machine that is "
            f"online (python -c \"import open_clip; open_clip.create_model_and_transforms("
            f"'{arch}', pretrained='{weights}')\") and copy the cache here "
            f"({'; '.join(where) or 'open_clip cache'}), or pass a local checkpoint file "
            f"({spec.split(':', 1)[0]}:{arch}:/path/to/checkpoint)")
    return OpenClipWeights(arch, weights, weights, quick_gelu, mean, std, "download")


def create_openclip_model(open_clip: Any, w: OpenClipWeights, device: str) -> Any:
    """The open_clip model (eval mode, on ``device``) for resolved weights."""
    kwargs: dict[str, Any] = {"device": device}
    if w.force_quick_gelu:
        kwargs["force_quick_gelu"] = True
    try:
        model = open_clip.create_model(w.arch, pretrained=w.pretrained, **kwargs)
    except Exception as e:
        raise DependencyError(f"{w.arch}:{w.weights}: open_clip could not load the model "
                              f"({type(e).__name__}: {e})") from e
    model.eval()
    return model
