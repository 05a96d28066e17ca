"""A trained policy small enough to travel in git: the acting networks of a run, float32, compressed.

Acting needs the controller only (``Learner.mac``: channel scorer, encoder, agent network and head); the
mixer, the target networks, the representation model and the optimiser serve learning. A policy file is
``lzma(torch.save({"format", "config", "controller"}))``: the run's resolved config (to rebuild the networks)
and the controller's state dict with every floating-point tensor in float32. It loads with
``torch.load(weights_only=True)`` (plain tensors and Python values, never pickled objects), and travels with a
SHA-256 of its bytes in the run file (``mask.transfer``), checked before anything is imported.

``mask export`` writes one beside each run file that has weights; ``mask import`` logs it as the run's
``POLICY_ARTIFACT``; ``mask eval`` and the robustness experiments act from it when the run has no ``model.pt``.
"""

from __future__ import annotations

import hashlib
import io
import lzma
from typing import Any

import torch

POLICY_FORMAT = "mask.policy.v1"
POLICY_ARTIFACT = "policy.pt.xz"  # the artifact name of an imported run's policy
POLICY_SUFFIX = ".policy.pt.xz"  # beside ``<experiment>-<run key>.json`` in an export folder
CONTROLLER_PREFIX = "mac."  # the controller's entries in ``Learner.state_dict()``
MAX_POLICY_BYTES = 16 * 2**20  # a policy file larger than this is not one (decompression bomb guard)


class PolicyError(ValueError):
    """A policy file that cannot be read: the message says what is wrong in one line."""


def controller_state(learner_state: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The controller's entries of a ``Learner.state_dict()`` (prefix removed), floating point as float32."""
    out = {}
    for key, value in learner_state.items():
        if key.startswith(CONTROLLER_PREFIX):
            t = value.detach().cpu()
            out[key[len(CONTROLLER_PREFIX) :]] = t.float() if t.is_floating_point() else t
    if not out:
        raise PolicyError("the learner state holds no controller ('mac.*' entries)")
    return out


def policy_bytes(config: dict[str, Any], controller: dict[str, torch.Tensor]) -> bytes:
    """The compressed policy file of ``controller`` (a state dict) for the run config ``config``.
    Deterministic: the same weights and config give the same bytes."""
    buf = io.BytesIO()
    state = {"format": POLICY_FORMAT, "config": dict(config), "controller": dict(sorted(controller.items()))}
    torch.save(state, buf)
    return lzma.compress(buf.getvalue(), preset=9 | lzma.PRESET_EXTREME)


def read_policy(data: bytes, where: str) -> dict[str, Any]:
    """The policy in ``data`` ({"format", "config", "controller"}); ``PolicyError`` naming ``where``."""
    try:
        dec = lzma.LZMADecompressor()
        raw = dec.decompress(data, max_length=MAX_POLICY_BYTES)
        if not dec.eof:
            raise PolicyError(f"{where}: not a policy file (larger than {MAX_POLICY_BYTES} bytes unpacked)")
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except PolicyError:
        raise
    except Exception as exc:  # noqa: BLE001 - lzma and torch raise several types for damaged data
        raise PolicyError(f"{where}: not a readable policy file ({type(exc).__name__})") from None
    if (
        not isinstance(state, dict)
        or state.get("format") != POLICY_FORMAT
        or not isinstance(state.get("config"), dict)
        or not isinstance(state.get("controller"), dict)
        or not all(isinstance(v, torch.Tensor) for v in state["controller"].values())
    ):
        raise PolicyError(f"{where}: not a {POLICY_FORMAT} policy file")
    return state


def same_policy(a: bytes, b: bytes) -> bool:
    """Whether two policy files hold the same config and the same tensors (their bytes may differ: another
    version of torch or liblzma writes the same weights differently)."""
    try:
        x, y = read_policy(a, "a"), read_policy(b, "b")
    except PolicyError:
        return False
    cx, cy = x["controller"], y["controller"]
    return (
        x["config"] == y["config"]
        and cx.keys() == cy.keys()
        and all(cx[k].dtype == cy[k].dtype and torch.equal(cx[k], cy[k]) for k in cx)
    )


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
