"""Providers against a scripted HTTP server on 127.0.0.1: success, timeout, 5xx/4xx retries, bad bodies, secrets."""
import base64
import http.server
import io
import json
import logging
import threading
import time

import imageio.v3 as iio
import numpy as np
import pytest
from scipy import stats

from broncho_jax.agents import (GeminiProvider, LLMGuidance, NavigationContext, OpenAIChatProvider, ProviderError,
                                SimulatedProvider, complete_with_retries)

SECRET = "sk-test-0123456789-SECRET"
VALID = '{"actions": ["Left", "Left", "Forward", "Forward", "Up"], "reasoning": "arrow lumen on the left"}'
RNG = np.random.default_rng(0)
OBS = RNG.integers(0, 256, (12, 16, 3), dtype=np.uint8)
ARROW = RNG.integers(0, 256, (12, 16, 3), dtype=np.uint8)


class Server:
  """Answers POSTs from a script of (status, body, delay_s, headers); records every request."""

  def __init__(self):
    self.script, self.requests = [], []
    server = self

    class Handler(http.server.BaseHTTPRequestHandler):
      def do_POST(self):
        length = int(self.headers.get("Content-Length", 0))
        body = self.rfile.read(length)
        server.requests.append({"path": self.path, "headers": self.headers, "body": body})
        status, payload, delay, extra, drip = server.script.pop(0) if len(server.script) > 1 else server.script[0]
        if delay:
          time.sleep(delay)
        if callable(payload):
          payload = payload(self)
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        try:
          self.send_response(status)
          for k, v in extra.items():
            self.send_header(k, v)
          self.send_header("Content-Length", str(len(data)))
          self.end_headers()
          if drip:  # one byte at a time, each well inside the client's socket timeout
            for i in range(len(data)):
              self.wfile.write(data[i:i + 1])
              self.wfile.flush()
              time.sleep(drip)
          else:
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):  # the client timed out and went away
          pass

      def log_message(self, *args):
        pass

    self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    self.httpd.daemon_threads = True
    self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
    self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.02,), daemon=True)
    self.thread.start()

  def respond(self, *entries):
    self.script = [tuple(e) + ({}, 0.0)[len(e) - 3:] for e in entries]


@pytest.fixture
def server():
  s = Server()
  yield s
  s.httpd.shutdown()
  s.httpd.server_close()


@pytest.fixture(autouse=True)
def api_keys(monkeypatch):
  monkeypatch.setenv("GEMINI_API_KEY", SECRET)
  monkeypatch.setenv("OPENAI_API_KEY", SECRET)


def gemini_ok(text=VALID):
  return {"candidates": [{"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": "STOP"}]}


def decode_png(b64: str) -> np.ndarray:
  return iio.imread(io.BytesIO(base64.b64decode(b64)), extension=".png")


def guidance(provider, **kw):
  kw = {"timeout_s": 2.0, "retries": 0, "backoff_s": 0.01, **kw}
  return LLMGuidance(provider, **kw)


def query(g):
  return g.query(OBS, ARROW, NavigationContext(step=7, target="RB1", subgoal_index=3, num_subgoals=9,
                                               subgoal_generation=4, terminal_generation=5))


def test_gemini_success_request_shape(server):
  server.respond((200, gemini_ok(), 0))
  result = query(guidance(GeminiProvider("gemini-test", base_url=server.url)))
  assert result.plan is not None and result.attempts == 1 and result.reason == "ok"
  req = server.requests[0]
  assert req["path"] == "/v1beta/models/gemini-test:generateContent"
  assert req["headers"]["x-goog-api-key"] == SECRET and SECRET not in req["path"]
  body = json.loads(req["body"])
  assert "bronchoscope" in body["systemInstruction"]["parts"][0]["text"]
  parts = body["contents"][0]["parts"]
  assert "Target segment: RB1" in parts[0]["text"] and "subgoal 4 of 9" in parts[0]["text"]
  assert [p["inline_data"]["mime_type"] for p in parts[1:]] == ["image/png", "image/png"]
  np.testing.assert_array_equal(decode_png(parts[1]["inline_data"]["data"]), OBS)  # RGB order survives
  np.testing.assert_array_equal(decode_png(parts[2]["inline_data"]["data"]), ARROW)
  assert body["generationConfig"]["responseMimeType"] == "application/json"
  assert body["generationConfig"]["responseSchema"]["properties"]["actions"]["items"]["enum"][0] == "Forward"


def test_openai_chat_success_request_shape(server):
  server.respond((200, {"choices": [{"message": {"role": "assistant", "content": VALID}}]}, 0))
  result = query(guidance(OpenAIChatProvider(server.url + "/v1", "qwen-vl", json_mode=True)))
  assert [a.name for a in result.plan.actions] == ["LEFT", "LEFT", "FORWARD", "FORWARD", "UP"]   # VALID's plan
  req = server.requests[0]
  assert req["path"] == "/v1/chat/completions" and req["headers"]["Authorization"] == f"Bearer {SECRET}"
  body = json.loads(req["body"])
  assert body["model"] == "qwen-vl" and body["response_format"] == {"type": "json_object"}
  system, user = body["messages"]
  assert system["role"] == "system" and user["content"][0]["type"] == "text"
  url = user["content"][1]["image_url"]["url"]
  assert url.startswith("data:image/png;base64,")
  np.testing.assert_array_equal(decode_png(url.split(",", 1)[1]), OBS)


def test_timeout_is_reported_not_raised(server):
  server.respond((200, gemini_ok(), 1.5))
  t0 = time.monotonic()
  result = query(guidance(GeminiProvider("g", base_url=server.url), timeout_s=0.3))
  assert result.plan is None and "timeout" in result.reason and result.attempts == 1
  assert time.monotonic() - t0 < 1.4


def test_a_dripping_body_cannot_outlast_the_timeout(server):
  server.respond((200, gemini_ok(), 0.0, {}, 0.05))
  t0 = time.monotonic()
  result = query(guidance(GeminiProvider("g", base_url=server.url), timeout_s=0.4))
  assert result.plan is None and "timeout" in result.reason and time.monotonic() - t0 < 1.5


def test_500_then_success_on_retry(server):
  server.respond((500, {"error": "overloaded"}, 0), (200, gemini_ok(), 0))
  result = query(guidance(GeminiProvider("g", base_url=server.url), retries=2))
  assert result.plan is not None and result.attempts == 2 and len(server.requests) == 2


def test_500_always_is_rejected_after_all_attempts(server):
  server.respond((503, {"error": "down"}, 0))
  result = query(guidance(GeminiProvider("g", base_url=server.url), retries=2))
  assert result.plan is None and "HTTP 503" in result.reason and result.attempts == 3 == len(server.requests)


def test_4xx_is_not_retried_but_429_is(server):
  server.respond((400, {"error": "bad request"}, 0))
  result = query(guidance(GeminiProvider("g", base_url=server.url), retries=3))
  assert result.plan is None and result.attempts == 1 and "HTTP 400" in result.reason
  server.respond((429, {"error": "slow down"}, 0), (200, gemini_ok(), 0))
  assert query(guidance(GeminiProvider("g", base_url=server.url), retries=1)).attempts == 2


@pytest.mark.parametrize("payload,why", [
    (b"<html>oops</html>", "not JSON"), (b'{"candidates": [', "not JSON"), (b"[1, 2]", "not an object"),
    ({"candidates": []}, "no candidates"), ({"candidates": [{"content": {"parts": [{"inline": 1}]}}]}, "no text"),
    (gemini_ok("Forward, Forward, Left"), "rejected"), (gemini_ok(VALID.replace("Up", "Switch")), "rejected")])
def test_bad_bodies_are_rejected_without_retry(server, payload, why):
  server.respond((200, payload, 0))
  result = query(guidance(GeminiProvider("g", base_url=server.url), retries=2))
  assert result.plan is None and why in result.reason and result.attempts == 1


def test_api_key_never_in_logs_or_messages(server, caplog, monkeypatch):
  echo = lambda handler: json.dumps({"echo": dict(handler.headers)}).encode()  # noqa: E731 - a leaky server
  server.respond((500, echo, 0))
  caplog.set_level(logging.DEBUG)
  result = query(guidance(GeminiProvider("g", base_url=server.url), retries=1))
  assert result.plan is None and "[REDACTED]" in result.reason
  with pytest.raises(ProviderError) as info:
    OpenAIChatProvider(server.url, "m").complete("s", "u", [OBS], 2.0)
  assert SECRET not in str(info.value) and SECRET not in caplog.text and SECRET not in result.reason
  assert SECRET not in repr(GeminiProvider("g", base_url=server.url).__dict__)
  monkeypatch.delenv("GEMINI_API_KEY")
  result = query(guidance(GeminiProvider("g", base_url=server.url)))
  assert result.plan is None and "GEMINI_API_KEY is not set" in result.reason


def test_redirect_is_refused_so_the_key_stays_home(server):
  other = Server()
  other.respond((200, gemini_ok(), 0))
  try:
    server.respond((307, b"", 0, {"Location": other.url + "/steal"}))
    result = query(guidance(GeminiProvider("g", base_url=server.url), retries=2))
    assert result.plan is None and "redirect refused" in result.reason and other.requests == []
  finally:
    other.httpd.shutdown()
    other.httpd.server_close()


def test_loopback_bypasses_environment_proxy_and_bad_urls_fail_early(server, monkeypatch):
  monkeypatch.setenv("http_proxy", "http://127.0.0.1:9")
  monkeypatch.setenv("HTTP_PROXY", "http://127.0.0.1:9")
  server.respond((200, gemini_ok(), 0))
  assert len(query(guidance(GeminiProvider("g", base_url=server.url))).plan.actions) == 5   # answered, not proxied
  for bad in ("file:///etc/passwd", "ftp://host", "http://user:pw@host", "http://host/?key=1"):
    with pytest.raises(ValueError, match="base_url"):
      GeminiProvider("g", base_url=bad)
  with pytest.raises(ValueError, match="model name"):
    GeminiProvider("../../admin")


def test_connection_refused_is_retried_then_reported():
  probe = Server()
  url = probe.url
  probe.httpd.shutdown()
  probe.httpd.server_close()
  result = query(guidance(GeminiProvider("g", base_url=url), retries=1))
  assert result.plan is None and "connection error" in result.reason and result.attempts == 2


# --- simulated provider ------------------------------------------------------------------------------------

def test_simulated_plan_follows_the_oracle_and_reports_latency_without_sleeping():
  provider = SimulatedProvider(lambda: [2, 6, 2, 0], latency_s=42.0, latency_jitter_s=7.0, seed=1,
                               simulated_time=True)
  t0 = time.monotonic()
  done = complete_with_retries(provider, "s", "u", [], timeout_s=120.0)
  assert time.monotonic() - t0 < 0.5 and done.latency_s == provider.last_latency_s > 0
  assert json.loads(done.text)["actions"] == ["Left", "Left", "Forward", "Forward", "Forward"]  # switch dropped


def test_simulated_timeout_counts_attempts_and_backoff():
  provider = SimulatedProvider(lambda: [0] * 5, latency_s=100.0, simulated_time=True)
  with pytest.raises(ProviderError) as info:
    complete_with_retries(provider, "s", "u", [], timeout_s=10.0, retries=2, backoff_s=1.0)
  assert info.value.attempts == 3 and info.value.latency_s == pytest.approx(3 * 10.0 + 1.0 + 2.0)


def test_simulated_error_rate_matches_a_binomial():
  provider = SimulatedProvider(lambda: [0] * 5, error_rate=0.3, seed=3, simulated_time=True)
  wrong = sum(sum(a != "Forward" for a in json.loads(provider.complete("s", "u", [], 1.0))["actions"])
              for _ in range(400))
  assert stats.binomtest(wrong, 2000, 0.3).pvalue > 1e-3
  always = SimulatedProvider(lambda: [0] * 5, error_rate=1.0, seed=0)
  assert "Forward" not in json.loads(always.complete("s", "u", [], 1.0))["actions"]
  with pytest.raises(ValueError, match="error_rate"):
    SimulatedProvider(lambda: [0], error_rate=1.5)
