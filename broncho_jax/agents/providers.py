"""LLM providers: Gemini generateContent, OpenAI-compatible chat (local VLM servers), and a simulated one.

One interface, `complete(system, user, images, timeout_s) -> str`, one attempt per call; the retry policy
lives once, in `complete_with_retries`: timeouts, connection errors, HTTP 5xx and 429 (rate limiting is
transient by definition) are retried with exponential backoff, every other 4xx is not (a bad request or a
bad key does not get better by asking again). Standard library only (urllib), since the thin runtime
imports this module; images are PNG-encoded with OpenCV.

Secrets: the API key is read from the environment at request time, sent only in a header, never stored on
the object, never put in a URL, and redacted from every error message (a hostile or buggy server may echo
request headers). Redirects are refused so the key header cannot follow a redirect to another host.
"""
from __future__ import annotations

import base64
import dataclasses
import http.client
import ipaddress
import json
import os
import re
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import Callable, Protocol, Sequence

import numpy as np

MAX_RESPONSE_BYTES = 4 << 20
_MODEL_NAME = re.compile(r"\A[A-Za-z0-9][A-Za-z0-9._-]*\Z")


class ProviderError(Exception):
  """One failed completion. `retryable` says whether asking again may help."""

  def __init__(self, message: str, *, retryable: bool, status: int | None = None):
    super().__init__(message)
    self.retryable, self.status = retryable, status
    self.attempts = 1
    self.latency_s: float | None = None


class Provider(Protocol):
  name: str

  def complete(self, system: str, user: str, images: Sequence[np.ndarray], timeout_s: float) -> str:
    """One attempt: the model's answer text, or ProviderError."""


def encode_png(image: np.ndarray) -> bytes:
  """PNG bytes of an RGB uint8 (H, W, 3) image."""
  import cv2  # local: only providers that send images need OpenCV
  img = np.asarray(image)
  if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
    raise ValueError(f"images must be RGB uint8 (H, W, 3); got {img.dtype} {img.shape}")
  ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
  if not ok:
    raise ValueError("cv2.imencode failed to encode the image as PNG")
  return buf.tobytes()


@dataclasses.dataclass
class Completion:
  text: str
  attempts: int
  latency_s: float


def complete_with_retries(provider: Provider, system: str, user: str, images: Sequence[np.ndarray], *,
                          timeout_s: float, retries: int = 2, backoff_s: float = 1.0,
                          sleep: Callable[[float], None] = time.sleep) -> Completion:
  """Calls `provider.complete` up to 1 + retries times. A simulated-time provider reports its latency
  instead of spending it, and its backoff is counted, not slept."""
  simulated = bool(getattr(provider, "simulated_time", False))
  start, spent = time.monotonic(), 0.0
  for attempt in range(1, retries + 2):
    try:
      text = provider.complete(system, user, images, timeout_s)
      spent += _attempt_latency(provider, simulated)
      return Completion(text, attempt, spent if simulated else time.monotonic() - start)
    except ProviderError as e:
      spent += _attempt_latency(provider, simulated)
      if not e.retryable or attempt == retries + 1:
        e.attempts = attempt
        e.latency_s = spent if simulated else time.monotonic() - start
        raise
      wait = backoff_s * 2 ** (attempt - 1)
      if simulated:
        spent += wait
      else:
        sleep(wait)
  raise AssertionError("unreachable")


def _attempt_latency(provider, simulated: bool) -> float:
  return float(getattr(provider, "last_latency_s", 0.0) or 0.0) if simulated else 0.0


# --- HTTP --------------------------------------------------------------------------------------------------

class _NoRedirect(urllib.request.HTTPRedirectHandler):
  def redirect_request(self, req, fp, code, msg, headers, newurl):
    raise ProviderError(f"HTTP {code}: redirect refused (the API key header must not follow it)",
                        retryable=False, status=code)


def _is_loopback(host: str) -> bool:
  if host == "localhost":
    return True
  try:
    return ipaddress.ip_address(host).is_loopback
  except ValueError:
    return False


class HTTPProvider:
  """Shared HTTP plumbing: URL checks, key from the environment, one POST with a JSON body."""
  name = "http"

  def __init__(self, base_url: str, api_key_env: str | None, max_response_bytes: int = MAX_RESPONSE_BYTES):
    parsed = urllib.parse.urlsplit(base_url)
    if parsed.scheme not in ("http", "https") or not parsed.hostname:
      raise ValueError(f"base_url must be an http(s) URL with a host, got {base_url!r}")
    if parsed.query or parsed.fragment or parsed.username or parsed.password:
      raise ValueError("base_url must not carry a query, fragment or credentials (keys come from the environment)")
    self.base_url = base_url.rstrip("/")
    self.api_key_env = api_key_env
    self.max_response_bytes = int(max_response_bytes)
    # Loopback servers (local VLMs, tests) bypass any proxy configured in the environment.
    proxies = {} if _is_loopback(parsed.hostname) else None
    self._opener = urllib.request.build_opener(urllib.request.ProxyHandler(proxies), _NoRedirect())

  def _api_key(self) -> str | None:
    return os.environ.get(self.api_key_env) if self.api_key_env else None

  def redact(self, text: str) -> str:
    key = self._api_key()
    return text.replace(key, "[REDACTED]") if key else text

  def _post(self, url: str, body: dict, headers: dict, timeout_s: float) -> dict:
    data = json.dumps(body).encode("utf-8")
    req = urllib.request.Request(url, data=data, method="POST",
                                 headers={"Content-Type": "application/json", **headers})
    where = urllib.parse.urlsplit(url).path
    # The socket timeout bounds each blocking operation; the deadline bounds the whole body, so a server
    # that drips bytes just under the socket timeout still cannot hold the robot past timeout_s.
    deadline = time.monotonic() + timeout_s
    try:
      with self._opener.open(req, timeout=timeout_s) as resp:
        raw = bytearray()
        while chunk := resp.read1(65536):
          raw += chunk
          if len(raw) > self.max_response_bytes:
            break
          if time.monotonic() > deadline:
            raise ProviderError(f"timeout after {timeout_s:.1f} s reading {where}", retryable=True)
    except ProviderError:
      raise
    except urllib.error.HTTPError as e:
      try:  # redact before truncating, so a cut can never leave part of the key behind
        snippet = self.redact(e.read(65536).decode("utf-8", "replace"))[:300]
      except Exception:  # noqa: BLE001 - the body is only a hint for the log
        snippet = ""
      retryable = e.code >= 500 or e.code == 429
      raise ProviderError(f"HTTP {e.code} from {where}: {snippet!r}", retryable=retryable, status=e.code) from None
    except urllib.error.URLError as e:
      timeout = isinstance(e.reason, (TimeoutError, socket.timeout))
      kind = "timeout" if timeout else "connection error"
      raise ProviderError(self.redact(f"{kind} for {where}: {e.reason}"), retryable=True) from None
    except (TimeoutError, socket.timeout):
      raise ProviderError(f"timeout after {timeout_s:.1f} s reading {where}", retryable=True) from None
    except (http.client.HTTPException, ConnectionError, OSError) as e:
      raise ProviderError(self.redact(f"connection error for {where}: {type(e).__name__}: {e}"),
                          retryable=True) from None
    if len(raw) > self.max_response_bytes:
      raise ProviderError(f"response from {where} exceeds {self.max_response_bytes} bytes", retryable=False)
    try:
      out = json.loads(bytes(raw).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
      raise ProviderError(f"response body from {where} is not JSON ({len(raw)} bytes)", retryable=False) from None
    if not isinstance(out, dict):
      raise ProviderError(f"response body from {where} is {type(out).__name__}, not an object", retryable=False)
    return out


def _shape_error(where: str, what: str) -> ProviderError:
  return ProviderError(f"unexpected response shape from {where}: {what}", retryable=False)


class GeminiProvider(HTTPProvider):
  """Google Gemini `generateContent` (the paper used Gemini 3 Flash), key in the x-goog-api-key header."""
  name = "gemini"

  def __init__(self, model: str, *, api_key_env: str = "GEMINI_API_KEY",
               base_url: str = "https://generativelanguage.googleapis.com", temperature: float = 0.0,
               max_output_tokens: int = 1024, response_schema: bool = True):
    if not _MODEL_NAME.match(model):
      raise ValueError(f"model name {model!r} must be letters, digits, '.', '_' or '-'")
    super().__init__(base_url, api_key_env)
    self.model, self.temperature, self.max_output_tokens = model, float(temperature), int(max_output_tokens)
    self.response_schema = response_schema

  def request_body(self, system: str, user: str, images: Sequence[np.ndarray]) -> dict:
    parts = [{"text": user}] + [
        {"inline_data": {"mime_type": "image/png", "data": base64.b64encode(encode_png(im)).decode("ascii")}}
        for im in images]
    config = {"responseMimeType": "application/json", "temperature": self.temperature,
              "maxOutputTokens": self.max_output_tokens}
    if self.response_schema:  # decoding constrained server-side; parse_plan still validates everything
      from broncho_jax.agents.llm import COMMAND_ACTIONS, PLAN_STEPS
      config["responseSchema"] = {
          "type": "OBJECT", "required": ["actions", "reasoning"],
          "properties": {"actions": {"type": "ARRAY", "minItems": PLAN_STEPS, "maxItems": PLAN_STEPS,
                                     "items": {"type": "STRING", "enum": list(COMMAND_ACTIONS)}},
                         "reasoning": {"type": "STRING"}}}
    return {"systemInstruction": {"parts": [{"text": system}]},
            "contents": [{"role": "user", "parts": parts}], "generationConfig": config}

  def complete(self, system: str, user: str, images: Sequence[np.ndarray], timeout_s: float) -> str:
    key = self._api_key()
    if not key:
      raise ProviderError(f"environment variable {self.api_key_env} is not set", retryable=False)
    url = f"{self.base_url}/v1beta/models/{self.model}:generateContent"
    out = self._post(url, self.request_body(system, user, images), {"x-goog-api-key": key}, timeout_s)
    candidates = out.get("candidates")
    if not candidates:
      feedback = out.get("promptFeedback")
      block = feedback.get("blockReason") if isinstance(feedback, dict) else None
      raise ProviderError(f"Gemini returned no candidates (blockReason={block!r})", retryable=False)
    first = candidates[0] if isinstance(candidates, list) else None
    content = first.get("content") if isinstance(first, dict) else None
    parts = content.get("parts") if isinstance(content, dict) else None
    if not isinstance(parts, list):
      raise _shape_error("Gemini", "candidates[0].content.parts missing")
    # Thinking models may return thought parts; the answer is the concatenation of the others.
    texts = [p["text"] for p in parts if isinstance(p, dict) and isinstance(p.get("text"), str)
             and not p.get("thought")]
    if not texts:
      raise _shape_error("Gemini", f"no text part (finishReason={first.get('finishReason')!r})")
    return "".join(texts)


class OpenAIChatProvider(HTTPProvider):
  """OpenAI-compatible /v1/chat/completions (vLLM, llama.cpp server, Ollama...), images as data: URLs."""
  name = "openai_chat"

  def __init__(self, base_url: str, model: str, *, api_key_env: str | None = "OPENAI_API_KEY",
               temperature: float = 0.0, max_tokens: int = 1024, json_mode: bool = False):
    base = base_url.rstrip("/")
    super().__init__(base[:-3] if base.endswith("/v1") else base, api_key_env)
    if not model or not isinstance(model, str):
      raise ValueError(f"model must be a non-empty string, got {model!r}")
    self.model, self.temperature, self.max_tokens = model, float(temperature), int(max_tokens)
    self.json_mode = json_mode

  def request_body(self, system: str, user: str, images: Sequence[np.ndarray]) -> dict:
    content = [{"type": "text", "text": user}] + [
        {"type": "image_url",
         "image_url": {"url": "data:image/png;base64," + base64.b64encode(encode_png(im)).decode("ascii")}}
        for im in images]
    body = {"model": self.model, "temperature": self.temperature, "max_tokens": self.max_tokens,
            "messages": [{"role": "system", "content": system}, {"role": "user", "content": content}]}
    if self.json_mode:
      body["response_format"] = {"type": "json_object"}
    return body

  def complete(self, system: str, user: str, images: Sequence[np.ndarray], timeout_s: float) -> str:
    key = self._api_key()  # optional: local servers usually need none
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    out = self._post(f"{self.base_url}/v1/chat/completions", self.request_body(system, user, images), headers,
                     timeout_s)
    choices = out.get("choices")
    first = choices[0] if isinstance(choices, list) and choices else None
    message = first.get("message") if isinstance(first, dict) else None
    text = message.get("content") if isinstance(message, dict) else None
    if not isinstance(text, str):
      raise _shape_error("chat completions", "choices[0].message.content is not a string")
    return text


# --- simulated ---------------------------------------------------------------------------------------------

# Malformed answers a real model has been seen to give, or that a hostile one could: all must be rejected.
MALFORMED_ANSWERS = (
    '{"actions": ["Forward", "Left", "Forward"], "reasoning": "too short"}',
    '{"actions": ["Forward", "Switch", "Forward", "Forward", "Forward"], "reasoning": "unknown action"}',
    'I think the scope should move Forward five times.',
    '{"actions": ["Forward", "Forward", "Forward", "Forward", "Forward"]',
    '{"actions": ["forward", "left", "left", "forward", "forward"], "reasoning": "wrong case"}',
    '{"plan": ["Forward", "Forward", "Forward", "Forward", "Forward"], "reasoning": "wrong key"}',
)


class SimulatedProvider:
  """An oracle-backed stand-in for the VLM: the oracle's next 5 actions as a JSON plan, with injected errors.

  `oracle_fn()` returns the expert's next actions (ints, best first); switches are dropped (the schema has
  none) and the plan is padded with Forward to 5 steps. Each step is replaced by a different motion action
  with probability `error_rate`; with probability `malformed_rate` the whole answer is one of
  MALFORMED_ANSWERS instead. Latency ~ N(latency_s, latency_jitter_s), clipped at 0; an attempt whose
  latency exceeds the timeout fails as a timeout. `simulated_time=True` reports the latency in
  `last_latency_s` without sleeping (fast closed-loop evaluation).
  """
  name = "simulated"

  def __init__(self, oracle_fn: Callable[[], Sequence[int]], *, error_rate: float = 0.0,
               malformed_rate: float = 0.0, latency_s: float = 0.0, latency_jitter_s: float = 0.0,
               seed: int = 0, simulated_time: bool = False, sleep: Callable[[float], None] = time.sleep):
    for name, p in (("error_rate", error_rate), ("malformed_rate", malformed_rate)):
      if not 0.0 <= p <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {p}")
    if latency_s < 0 or latency_jitter_s < 0:
      raise ValueError(f"latencies must be >= 0, got {latency_s}, {latency_jitter_s}")
    self.oracle_fn, self.error_rate, self.malformed_rate = oracle_fn, float(error_rate), float(malformed_rate)
    self.latency_s, self.latency_jitter_s = float(latency_s), float(latency_jitter_s)
    self.simulated_time, self._sleep = simulated_time, sleep
    self._rng = np.random.default_rng(seed)
    self.last_latency_s: float | None = None
    self.last_wrong_steps = 0
    self.calls = 0

  def complete(self, system: str, user: str, images: Sequence[np.ndarray], timeout_s: float) -> str:
    from broncho_jax.agents.llm import PLAN_STEPS, plan_to_json  # local: llm imports this module
    self.calls += 1
    latency = max(0.0, self.latency_s + self.latency_jitter_s * float(self._rng.standard_normal()))
    if latency > timeout_s:
      self._spend(timeout_s)
      raise ProviderError(f"simulated timeout ({latency:.1f} s > {timeout_s:.1f} s)", retryable=True)
    self._spend(latency)
    if self._rng.random() < self.malformed_rate:
      self.last_wrong_steps = PLAN_STEPS
      return MALFORMED_ANSWERS[int(self._rng.integers(len(MALFORMED_ANSWERS)))]
    steps = [int(a) for a in self.oracle_fn() if 0 <= int(a) <= 5][:PLAN_STEPS]
    steps += [0] * (PLAN_STEPS - len(steps))
    wrong = 0
    for i in range(PLAN_STEPS):
      if self._rng.random() < self.error_rate:
        others = [a for a in range(6) if a != steps[i]]
        steps[i] = others[int(self._rng.integers(len(others)))]
        wrong += 1
    self.last_wrong_steps = wrong
    return plan_to_json(steps, f"simulated oracle plan ({wrong} injected error(s))")

  def _spend(self, seconds: float) -> None:
    self.last_latency_s = seconds
    if not self.simulated_time and seconds > 0:
      self._sleep(seconds)
