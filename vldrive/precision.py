"""What this CPU computes natively in reduced precision, for the choices that depend on it.

bf16 is 4–6× faster than fp32 on a CPU with bf16 arithmetic (AMX, AVX512-BF16: the Xeon this
project was first measured on) and ~90× *slower* on one without (an AVX2-only AMD EPYC: a
1024² bf16 matmul at 0.8 GFLOP/s against fp32's 72, 2 threads, torch 2.13.0+cpu), where torch
emulates it. oneDNN's bf16 convolutions go further and refuse to run at all there. So the
training's autocast default, the fast encoder's packed convolutions and the server's start-up
warning ask here instead of assuming one machine.
"""
from __future__ import annotations

import functools

import torch

__all__ = ["native_bf16", "native_fp16", "describe"]


def _mkldnn_says(check: str) -> bool:
    fn = getattr(torch.ops.mkldnn, check, None)
    try:
        return bool(fn()) if fn is not None else False
    except RuntimeError:
        return False


@functools.cache
def native_bf16() -> bool:
    """True where oneDNN runs bf16 on this CPU's own instructions (avx512bw/vl/dq with
    AVX512-BF16 or AMX, or avx_ne_convert)."""
    return torch.backends.mkldnn.is_available() and _mkldnn_says("_is_mkldnn_bf16_supported")


@functools.cache
def native_fp16() -> bool:
    return torch.backends.mkldnn.is_available() and _mkldnn_says("_is_mkldnn_fp16_supported")


def describe() -> str:
    cap = torch.backends.cpu.get_cpu_capability()
    return (f"cpu capability {cap}, bf16 {'native' if native_bf16() else 'emulated'}, "
            f"fp16 {'native' if native_fp16() else 'emulated'}")
