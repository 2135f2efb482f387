"""The paper's VLM ambiguity assessor over the OpenAI-compatible Chat Completions API.

Protocol (paper Sec. IV-A and V-A): the prompt is (i) a short instruction asking whether the
part's pose is ambiguous from this view, answering only Yes or No; (ii) the ``K_u``
low-entropy exemplar crops labelled ``No`` and the ``K_a`` high-entropy ones labelled
``Yes`` (as few-shot user/assistant turns, in that order); (iii) the query crop. Images are
base64 PNG data URLs. Decoding is deterministic (``temperature=0``, ``top_p=1``,
``max_tokens=1``) with ``logprobs`` and ``top_logprobs``, and (Eq. 2)

    p_amb = exp(l_Yes) / (exp(l_Yes) + exp(l_No)),

where ``l_Yes`` / ``l_No`` merge the case and whitespace variants of each word (log-sum-exp).
If only one of the two words is among the returned top log-probabilities, the other is
bounded by the smallest returned log-probability (so p_amb is a conservative estimate); if
neither is, or the response carries no log-probabilities, :class:`VLMError` says so.

Works with OpenAI (``gpt-4o``, the paper's model) and local OpenAI-compatible servers (vLLM,
llama.cpp server, Ollama) that return log-probabilities. Model, base URL and key come from
the arguments or ``ACTIVEPOSE_VLM_MODEL`` / ``OPENAI_BASE_URL`` / ``OPENAI_API_KEY``. The key
is sent only in the ``Authorization`` header: it never appears in reprs, logs, caches,
recordings or error messages. Timeouts and HTTP 429/5xx are retried with exponential
backoff (honouring ``Retry-After``); everything else fails loudly — there is no silent
fallback to another assessor. A disk cache keyed by (image hash, prompt, model, endpoint)
makes reruns free.

Prompt variants for the paper's ablation: ``exemplars`` (default), ``text_only`` (no
exemplars) and ``random_exemplars`` (same counts and labels, drawn at random from the low
and high entropy pools instead of the extremes; the caller passes those pools).
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import logging
import math
import os
import pathlib
import random
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from activepose_envs.cache import cache_dir as _cache_dir
from activepose_envs.cache import load_entry, write_text

from .base import Exemplars

log = logging.getLogger(__name__)

INSTRUCTION = (
    "You are inspecting a textureless, nearly symmetric industrial metal part{desc}. "
    "Its 6D pose is ambiguous from a viewpoint when the view does not show the feature that "
    "breaks its symmetry, so several orientations explain the image equally well. "
    "Is the pose of the part ambiguous from the viewpoint of the image? Answer with exactly one word: Yes or No."
)
QUERY_TEXT = "Query view. Is the pose ambiguous from this viewpoint? Answer Yes or No."


class VLMError(RuntimeError):
    """The VLM assessor could not produce p_amb (the message says why and what to check)."""


class PromptVariant(str, Enum):
    EXEMPLARS = "exemplars"
    TEXT_ONLY = "text_only"
    RANDOM_EXEMPLARS = "random_exemplars"


@dataclass(frozen=True)
class VLMConfig:
    """Endpoint and decoding settings. ``api_key`` is never shown (``repr=False``)."""

    model: str = field(default_factory=lambda: os.environ.get("ACTIVEPOSE_VLM_MODEL", "gpt-4o"))
    base_url: str = field(default_factory=lambda: os.environ.get("OPENAI_BASE_URL", "https://api.openai.com/v1"))
    api_key: str | None = field(default_factory=lambda: os.environ.get("OPENAI_API_KEY"), repr=False)
    timeout_s: float = 30.0
    max_retries: int = 4
    backoff_s: float = 1.0  # first retry delay; doubles each time (with +-20% jitter)
    max_backoff_s: float = 30.0
    top_logprobs: int = 20
    cache_dir: pathlib.Path | None = field(
        default_factory=lambda: _cache_dir("vlm")
    )


def png_data_url(img: NDArray[np.uint8]) -> str:
    """A base64 ``data:image/png`` URL of an RGB image."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _user_image_turn(text: str, img: NDArray[np.uint8]) -> dict[str, Any]:
    return {"role": "user", "content": [{"type": "text", "text": text},
                                        {"type": "image_url", "image_url": {"url": png_data_url(img)}}]}


def yes_no_probability(top_logprobs: Sequence[dict[str, Any]]) -> tuple[float, float, float]:
    """``(p_amb, l_yes, l_no)`` from one token's ``top_logprobs`` list (Eq. 2)."""
    yes, no, all_lp = [], [], []
    for entry in top_logprobs:
        tok = str(entry.get("token", "")).strip().lower()
        lp = entry.get("logprob")
        if lp is None or not math.isfinite(float(lp)):
            continue
        all_lp.append(float(lp))
        if tok == "yes":
            yes.append(float(lp))
        elif tok == "no":
            no.append(float(lp))
    if not yes and not no:
        raise VLMError(
            "the VLM's top log-probabilities contain neither 'Yes' nor 'No' (got tokens "
            f"{[str(e.get('token')) for e in top_logprobs][:8]}); the model did not follow the Yes/No instruction"
        )
    floor = min(all_lp)
    l_yes = float(np.logaddexp.reduce(yes)) if yes else floor
    l_no = float(np.logaddexp.reduce(no)) if no else floor
    p = 1.0 / (1.0 + math.exp(l_no - l_yes))
    return p, l_yes, l_no


class VLMAssessor:
    """p_amb from a VLM (see the module docstring)."""

    def __init__(self, exemplars: Exemplars | None, config: VLMConfig | None = None,
                 variant: PromptVariant | str = PromptVariant.EXEMPLARS, object_description: str = "",
                 random_pools: Exemplars | None = None, seed: int = 0):
        self.config = config or VLMConfig()
        self.variant = PromptVariant(variant)
        if self.variant is PromptVariant.EXEMPLARS and exemplars is None:
            raise ValueError("the 'exemplars' prompt needs the U/A exemplar crops")
        if self.variant is PromptVariant.RANDOM_EXEMPLARS:
            if random_pools is None or exemplars is None:
                raise ValueError("'random_exemplars' needs the exemplars (for the counts) and the low/high entropy pools")
            rng = random.Random(seed)
            nu, na = len(exemplars.unambiguous), len(exemplars.ambiguous)
            if len(random_pools.unambiguous) < nu or len(random_pools.ambiguous) < na:
                raise ValueError("the random pools are smaller than the exemplar counts")
            exemplars = Exemplars(tuple(rng.sample(list(random_pools.unambiguous), nu)),
                                  tuple(rng.sample(list(random_pools.ambiguous), na)))
        self.exemplars = None if self.variant is PromptVariant.TEXT_ONLY else exemplars
        self.instruction = INSTRUCTION.format(desc=f" ({object_description})" if object_description else "")
        self._prefix = self._prefix_messages()
        self._prompt_hash = hashlib.sha256(json.dumps(self._prefix, sort_keys=True).encode()).hexdigest()
        self.last_latency_s: list[float] = []
        self.requests_made = 0

    def __repr__(self) -> str:
        return f"VLMAssessor(model={self.config.model!r}, base_url={self.config.base_url!r}, variant={self.variant.value})"

    # ------------------------------------------------------------------ prompt
    def _prefix_messages(self) -> list[dict[str, Any]]:
        msgs: list[dict[str, Any]] = [{"role": "system", "content": self.instruction}]
        if self.exemplars is not None:
            k = 1
            for img in self.exemplars.unambiguous:
                msgs += [_user_image_turn(f"Example {k}.", img), {"role": "assistant", "content": "No"}]
                k += 1
            for img in self.exemplars.ambiguous:
                msgs += [_user_image_turn(f"Example {k}.", img), {"role": "assistant", "content": "Yes"}]
                k += 1
        return msgs

    def messages(self, crop: NDArray[np.uint8]) -> list[dict[str, Any]]:
        """The full Chat Completions ``messages`` for one query crop."""
        return self._prefix + [_user_image_turn(QUERY_TEXT, crop)]

    def request_body(self, crop: NDArray[np.uint8]) -> dict[str, Any]:
        return {"model": self.config.model, "messages": self.messages(crop), "temperature": 0, "top_p": 1,
                "max_tokens": 1, "logprobs": True, "top_logprobs": self.config.top_logprobs}

    # ------------------------------------------------------------------ cache
    def _cache_path(self, crop: NDArray[np.uint8]) -> pathlib.Path | None:
        if self.config.cache_dir is None:
            return None
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(crop, dtype=np.uint8).tobytes())
        h.update(str(np.asarray(crop).shape).encode())
        h.update(self._prompt_hash.encode())
        h.update(self.config.model.encode())
        h.update(self.config.base_url.rstrip("/").encode())
        return pathlib.Path(self.config.cache_dir) / f"{h.hexdigest()}.json"

    # ------------------------------------------------------------------ HTTP
    def _post(self, body: dict[str, Any]) -> dict[str, Any]:
        cfg = self.config
        url = cfg.base_url.rstrip("/") + "/chat/completions"
        data = json.dumps(body).encode()
        headers = {"Content-Type": "application/json"}
        if cfg.api_key:
            headers["Authorization"] = f"Bearer {cfg.api_key}"
        last = ""
        for attempt in range(cfg.max_retries + 1):
            delay = min(cfg.max_backoff_s, cfg.backoff_s * 2**attempt) * random.uniform(0.8, 1.2)
            try:
                self.requests_made += 1
                req = urllib.request.Request(url, data=data, headers=headers, method="POST")
                with urllib.request.urlopen(req, timeout=cfg.timeout_s) as resp:
                    raw = resp.read()
                try:
                    return json.loads(raw)
                except json.JSONDecodeError as e:
                    raise VLMError(f"the VLM endpoint {url} returned malformed JSON ({e.msg} at {e.pos})") from None
            except urllib.error.HTTPError as e:
                if e.code == 429 or e.code >= 500:
                    ra = e.headers.get("Retry-After") if e.headers else None
                    if ra:
                        try:
                            delay = min(cfg.max_backoff_s, float(ra))
                        except ValueError:
                            pass
                    last = f"HTTP {e.code}"
                elif e.code in (401, 403):
                    raise VLMError(f"the VLM endpoint {url} refused the request (HTTP {e.code}): check the API key "
                                   "(OPENAI_API_KEY or VLMConfig.api_key) and the model's access") from None
                else:
                    body_text = _safe_body(e)
                    if cfg.api_key:
                        body_text = body_text.replace(cfg.api_key, "***")
                    raise VLMError(f"the VLM endpoint {url} rejected the request (HTTP {e.code}): {body_text}") from None
            except (TimeoutError, urllib.error.URLError, ConnectionError, OSError) as e:
                reason = getattr(e, "reason", e)
                last = f"timeout after {cfg.timeout_s:g} s" if isinstance(reason, TimeoutError) or "timed out" in str(reason) else f"{type(e).__name__}: {reason}"
            if attempt < cfg.max_retries:
                log.warning("VLM request failed (%s); retry %d/%d in %.1f s", last, attempt + 1, cfg.max_retries, delay)
                time.sleep(delay)
        raise VLMError(f"the VLM endpoint {url} failed after {cfg.max_retries + 1} attempts (last: {last}); "
                       "the VLM assessor was requested, so no other assessor is used in its place")

    # ------------------------------------------------------------------ API
    def assess_one(self, crop: NDArray[np.uint8]) -> float:
        crop = np.asarray(crop)
        if crop.ndim != 3 or crop.shape[2] != 3 or crop.dtype != np.uint8:
            raise ValueError(f"the query crop must be an (H, W, 3) uint8 RGB image, got {crop.shape} {crop.dtype}")
        t0 = time.perf_counter()
        path = self._cache_path(crop)
        if path is not None:  # a damaged entry is named in the log and fetched again
            p = load_entry(path, lambda f: float(json.loads(f.read_text())["p_amb"]))
            if p is not None:
                self.last_latency_s.append(time.perf_counter() - t0)
                return p
        resp = self._post(self.request_body(crop))
        try:
            lp = resp["choices"][0]["logprobs"]["content"][0]["top_logprobs"]
        except (KeyError, IndexError, TypeError):
            raise VLMError(
                "the VLM response has no usable log-probabilities (choices[0].logprobs.content[0].top_logprobs); "
                f"use a model/server that supports logprobs (model {self.config.model!r})"
            ) from None
        if not lp:
            raise VLMError("the VLM response's top_logprobs list is empty; the server must return top_logprobs")
        p, l_yes, l_no = yes_no_probability(lp)
        if path is not None:
            write_text(path, json.dumps({"p_amb": p, "l_yes": l_yes, "l_no": l_no, "model": self.config.model}))
        self.last_latency_s.append(time.perf_counter() - t0)
        return p

    def assess(self, crops: Sequence[NDArray[np.uint8]]) -> NDArray[np.float64]:
        """p_amb for each crop (one request per crop; cached ones cost nothing)."""
        return np.array([self.assess_one(c) for c in crops], dtype=np.float64)


def _safe_body(e: urllib.error.HTTPError) -> str:
    try:
        text = e.read().decode("utf-8", "replace")[:300]
    except Exception:  # pragma: no cover
        return "(no body)"
    return text
