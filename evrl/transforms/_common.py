"""Helpers shared by the event transforms: input checks, reset masks, sensor sizes, generators."""
from __future__ import annotations

import math
import numbers

import torch
from numba import njit
from tensordict import TensorDictBase

from evrl.events import counts_to_offsets

# ITU-R BT.601 luma weights.
BT601 = (0.299, 0.587, 0.114)
_BT601 = torch.tensor(BT601, dtype=torch.float32)
# Luminance of uint8 RGB is ``(r w_r + g w_g) + b w_b`` on ``c = u8 / 255``, all float32: each channel's product
# takes one of 256 values, tabled here with the same torch ops as the float path, so the fused kernel below sums
# the same three float32 numbers in the same order (bit for bit the torch path's; tested on all 2^24 colours).
_RGB8_TABLE = ((torch.arange(256, dtype=torch.float32) / 255.0)[None] * _BT601[:, None]).contiguous().numpy()


@njit(cache=True)
def _rgb8_luminance(rgb, table, out):
    for i in range(rgb.shape[0]):
        out[i] = (table[0, rgb[i, 0]] + table[1, rgb[i, 1]]) + table[2, rgb[i, 2]]


def luminance(pixels: torch.Tensor, batch_dims: int, key: str = "pixels") -> torch.Tensor:
    """Frames ``[*B, H, W, 3]`` / ``[*B, H, W]`` (uint8, or float in [0, 1]) -> intensity ``[*B, H, W]`` in [0, 1]."""
    nd = pixels.ndim - batch_dims
    if nd not in (2, 3) or (nd == 3 and pixels.shape[-1] != 3):
        raise ValueError(
            f"{key!r} must be [*B, H, W, 3] (RGB) or [*B, H, W] (grayscale) with batch dims {batch_dims}, "
            f"got shape {tuple(pixels.shape)}."
        )
    if pixels.shape[batch_dims] == 0 or pixels.shape[batch_dims + 1] == 0:
        raise ValueError(f"{key!r} frames must have at least one pixel, got shape {tuple(pixels.shape)}.")
    if pixels.dtype == torch.uint8:
        if nd == 3 and pixels.device.type == "cpu":  # the fused table kernel: one pass, no float copies
            rgb = pixels.reshape(-1, 3).contiguous()
            out = torch.empty(rgb.shape[0], dtype=torch.float32)
            _rgb8_luminance(rgb.numpy(), _RGB8_TABLE, out.numpy())
            return out.reshape(pixels.shape[:-1])
        img = pixels.to(torch.float32) / 255.0
    elif pixels.dtype.is_floating_point:
        img = pixels.to(torch.float32)
        lo, hi = (float(v) for v in torch.aminmax(img)) if img.numel() else (0.0, 0.0)
        if lo != lo or hi != hi:  # min / max propagate NaN; +-inf fail the range check below
            raise ValueError(f"{key!r} holds NaN values (shape {tuple(pixels.shape)}, dtype {pixels.dtype}).")
        if lo < 0.0 or hi > 1.0:
            raise ValueError(
                f"{key!r} as float must lie in [0, 1] (negative intensities are not physical), "
                f"got values in [{lo:.4g}, {hi:.4g}] (dtype {pixels.dtype})."
            )
    else:
        raise ValueError(f"{key!r} must be uint8 or floating point, got dtype {pixels.dtype}.")
    if nd == 3:  # per channel, not a matmul: a BLAS dot may fuse or reorder the sum (then no kernel could match)
        w = _BT601.to(img.device)
        img = (img[..., 0] * w[0] + img[..., 1] * w[1]) + img[..., 2] * w[2]
    return img


def read_time(td: TensorDictBase, key: str = "time") -> torch.Tensor:
    """Simulated time ``[*B, 1]`` (or ``[*B]``) -> float64 ``[N]`` (batch flattened)."""
    t = td.get(key, None)
    if t is None:
        raise KeyError(f"expected a simulated-time entry {key!r} (seconds since episode start) in the TensorDict.")
    shape = tuple(td.batch_size)
    if tuple(t.shape) not in (shape, shape + (1,)) or not t.dtype.is_floating_point:
        raise ValueError(
            f"{key!r} must be a float tensor of shape {shape + (1,)} (simulated seconds), "
            f"got shape {tuple(t.shape)} and dtype {t.dtype}."
        )
    t = t.reshape(-1).to(torch.float64)
    if not math.isfinite(float(t.sum())):  # one reduction: a NaN or an inf makes the float64 sum non-finite
        raise ValueError(f"{key!r} holds NaN or inf values: {t.tolist()[:8]}.")
    return t


def reset_rows(tensordict: TensorDictBase, reset_key: str = "_reset") -> torch.Tensor:
    """The reset mask of a ``_reset`` call, flattened to ``[N]`` (all true when absent)."""
    batch = tuple(tensordict.batch_size)
    r = tensordict.get(reset_key, None)
    if r is None:
        return torch.ones(int(torch.Size(batch).numel()), dtype=torch.bool)
    if r.ndim > len(batch):
        r = r.reshape(*batch, -1).any(-1)
    return r.reshape(-1).to(torch.bool)


def make_generator(seed: int | None) -> torch.Generator:
    g = torch.Generator()
    if seed is None:
        g.seed()
    else:
        g.manual_seed(int(seed))
    return g


def check_positive(name: str, value: float, allow_zero: bool = True) -> float:
    """``value`` as a float, or a ``ValueError`` naming ``name``: it must be finite and positive (or zero)."""
    value = float(value)
    ok = value >= 0 if allow_zero else value > 0
    if not ok or not math.isfinite(value):
        expected = "a finite non-negative number" if allow_zero else "a finite positive number"
        raise ValueError(f"{name} must be {expected}, got {value}.")
    return value


def check_positive_int(name: str, value) -> int:
    """``value`` as an int, or a ``ValueError`` naming ``name``: a positive integer (not a bool, not 2.7)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or int(value) != value or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}.")
    return int(value)


def sensor_size_from_parent(transform, sensor_size, pixels_key: str = "pixels") -> tuple[int, int]:
    """``(W, H)`` from the argument or, failing that, from the parent env's ``pixels`` spec."""
    if sensor_size is not None:
        w, h = (int(s) for s in sensor_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"sensor_size must be (width, height) with positive entries, got {tuple(sensor_size)}.")
        return w, h
    parent = transform.parent
    if parent is not None:
        spec = parent.full_observation_spec.get(pixels_key, None)
        if spec is not None:
            shape = spec.shape[len(parent.batch_size):]
            h, w = (shape[0], shape[1])
            return int(w), int(h)
    raise ValueError(
        f"{type(transform).__name__} needs the sensor size: pass sensor_size=(width, height), or use it in an env "
        f"whose observation spec has {pixels_key!r}."
    )


# Events under construction are (frac [E] float64 in [0, 1], code [E] int64), with
# code = env << 32 | pixel << 1 | (p > 0) and pixel = y * W + x: integers sort fast (radix) and decode cheaply.
_ENV_SHIFT = 32
_FRAC_BITS = 24  # window resolution 2**-24 (0.3 ns of a 5 ms step)


def event_code(env: torch.Tensor, pixel: torch.Tensor, on: torch.Tensor) -> torch.Tensor:
    return (env << _ENV_SHIFT) | (pixel << 1) | on.to(torch.int64)


def random_events(
    counts: torch.Tensor, pixels: torch.Tensor | int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Events at uniformly random times of each env's window, ``counts[i]`` for env ``i``, random polarity.

    ``pixels`` is the number of pixels (uniform over them) or a tensor of candidate pixel indices.
    Returns ``(frac, code)``, unsorted.
    """
    counts = counts.to(torch.int64)
    env = torch.repeat_interleave(torch.arange(counts.numel()), counts)
    e = env.numel()
    if isinstance(pixels, int):
        pix = torch.randint(pixels, (e,), generator=generator)
    else:
        pix = pixels[torch.randint(pixels.numel(), (e,), generator=generator)]
    frac = torch.rand(e, generator=generator, dtype=torch.float64)
    return frac, event_code(env, pix, torch.randint(2, (e,), generator=generator))


def assemble(
    frac: torch.Tensor, code: torch.Tensor, t0: torch.Tensor, dt: torch.Tensor, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort events by (env, time) and decode them into the CSR table; ``t = t0[env] + frac * dt[env]``.

    The sort key is ``env << 25 | round(frac * 2**24)`` (int32 up to 64 envs, else int64; radix-sorted, ties
    keep their order), and times are computed from the key, so ``t`` never decreases within an env.
    """
    n_env = t0.numel()
    env = code >> _ENV_SHIFT
    q = torch.round(frac.clamp(0.0, 1.0) * float(2**_FRAC_BITS))
    small = max(1, (n_env - 1).bit_length()) + _FRAC_BITS + 1 <= 31
    dtype = torch.int32 if small else torch.int64
    key = (env.to(dtype) << (_FRAC_BITS + 1)) | q.to(dtype)
    key, order = torch.sort(key, stable=True)
    code = torch.take(code, order)
    env = (key >> (_FRAC_BITS + 1)).to(torch.int64)
    frac64 = (key & ((1 << (_FRAC_BITS + 1)) - 1)).to(torch.float64) * (1.0 / 2**_FRAC_BITS)
    t = torch.addcmul(torch.take(t0, env), frac64, torch.take(dt, env)).to(torch.float32)
    pix = ((code & 0xFFFFFFFF) >> 1).to(torch.float32)  # exact below 2**24 pixels; float division beats //
    y = torch.floor((pix + 0.5) * (1.0 / width))
    x = pix - y * width
    values = torch.stack([x, y, t, (code & 1).to(torch.float32) * 2 - 1], -1)
    return values, counts_to_offsets(torch.bincount(env, minlength=n_env))
