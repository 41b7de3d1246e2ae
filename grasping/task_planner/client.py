"""An OpenAI-compatible chat-completions client (standard library only) with a whole-plan deadline."""

from __future__ import annotations

import http.client
import ipaddress
import json
import os
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Callable, List, Optional, Tuple

from grasping.task_planner.vote import LLMEndpointError

# --------------------------------------------------------------------------------------------- client


def _env(name: str, default: Optional[str]) -> Optional[str]:
    value = os.environ.get(name, "").strip()
    return value or default


def _is_loopback(host: Optional[str]) -> bool:
    if not host:
        return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _server_message(body: bytes) -> str:
    """The error message in an OpenAI-style error body, else the body's start; one line, short."""
    text = body.decode("utf-8", errors="replace")
    message: Any = None
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    if isinstance(data, dict):
        err = data.get("error", data.get("detail", data.get("message")))
        if isinstance(err, dict):
            message = err.get("message") or err.get("code") or err.get("type")
        elif err:
            message = err
    message = " ".join(str(message if message is not None else text).split())
    if len(message) > 200:
        message = message[:197] + "..."
    return message or "no message"


def _completion_text(data: Any) -> str:
    choice = data["choices"][0]
    content = choice["message"]["content"]
    if content is None:
        return ""
    if isinstance(content, list):  # content parts
        return "".join(p.get("text", "") if isinstance(p, dict) else str(p) for p in content)
    return str(content)


_HINTS = {
    401: "check the API key (OPENAI_API_KEY or --api-key)",
    403: "check the API key (OPENAI_API_KEY or --api-key) and that it may use model {model!r}",
    404: "check the base URL (usually ending in /v1) and the model name {model!r}",
    400: "check the model name {model!r} and that the server speaks the OpenAI chat-completions API",
    422: "check the model name {model!r} and that the server speaks the OpenAI chat-completions API",
}


class _Deadline:
    """The sockets one request opened, shut down when its deadline passes: a blocked connect, header or body
    read then returns at once, however slowly the server trickles bytes (per-read socket timeouts do not
    bound a whole answer)."""

    def __init__(self, seconds: float) -> None:
        self._lock = threading.Lock()
        self._sockets: List[socket.socket] = []
        self.expired = False
        self._timer = threading.Timer(max(seconds, 0.0), self._expire)
        self._timer.daemon = True
        self._timer.start()

    def add(self, sock: socket.socket) -> None:
        with self._lock:
            self._sockets.append(sock)
            if self.expired:
                _shutdown(sock)

    def _expire(self) -> None:
        with self._lock:
            self.expired = True
            for sock in self._sockets:
                _shutdown(sock)

    def cancel(self) -> None:
        self._timer.cancel()


def _shutdown(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:  # already closed
        pass


def _tracked(connection_class: type, client: "ChatCompletionsClient") -> type:
    """``connection_class`` reporting each socket it connects to the client's current request deadline."""

    class Tracked(connection_class):  # type: ignore[misc, valid-type]
        def connect(self) -> None:
            super().connect()
            if client._deadline is not None:
                client._deadline.add(self.sock)

    return Tracked


class _HTTPHandler(urllib.request.HTTPHandler):
    def __init__(self, client: "ChatCompletionsClient") -> None:
        super().__init__()
        self._connection = _tracked(http.client.HTTPConnection, client)

    def http_open(self, req):  # noqa: ANN001 - urllib's signature
        return self.do_open(self._connection, req)


class _HTTPSHandler(urllib.request.HTTPSHandler):
    def __init__(self, client: "ChatCompletionsClient") -> None:
        super().__init__()
        self._connection = _tracked(http.client.HTTPSConnection, client)

    def https_open(self, req):  # noqa: ANN001 - urllib's signature
        return self.do_open(self._connection, req, context=self._context)


class ChatCompletionsClient:
    """Minimal OpenAI-compatible chat-completions client: one completion per call, with retries.

    Retried (up to ``max_retries`` times, sleeping ``retry_backoff_s * 2**i``) while the deadline allows:
    connection errors, HTTP 429 and 5xx. Any other HTTP error raises :class:`LLMEndpointError` at once with
    the status and the server's message. ``timeout_s`` bounds one :meth:`complete` call, retries included;
    a caller with a deadline of its own (the planner's, over all samples) passes it instead.
    ``requests`` and ``retries`` count what was sent.
    """

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: Optional[str] = None,
        *,
        temperature: float = 0.7,
        timeout_s: float = 120.0,
        max_retries: int = 3,
        retry_backoff_s: float = 0.5,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        parsed = urllib.parse.urlsplit(base_url.strip())
        if parsed.scheme not in ("http", "https") or not parsed.hostname:
            raise ValueError(f"the LLM base URL {base_url!r} is not an http:// or https:// URL")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if max_retries < 0 or retry_backoff_s < 0:
            raise ValueError("max_retries and retry_backoff_s must not be negative")
        self.url = base_url.strip().rstrip("/") + "/chat/completions"
        self.model = model
        self.api_key = api_key or None
        self.temperature = temperature
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.retry_backoff_s = retry_backoff_s
        self._sleep = sleep
        self._deadline: Optional[_Deadline] = None
        handlers: List[Any] = [_HTTPHandler(self), _HTTPSHandler(self)]
        if _is_loopback(parsed.hostname):
            handlers.append(urllib.request.ProxyHandler({}))
        self._opener = urllib.request.build_opener(*handlers)
        self.requests = 0
        self.retries = 0

    def _request(self, prompt: str) -> urllib.request.Request:
        body = {"model": self.model, "messages": [{"role": "user", "content": prompt}], "temperature": self.temperature}
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        return urllib.request.Request(self.url, data=json.dumps(body).encode("utf-8"), headers=headers, method="POST")

    def _timed_out(self, budget_s: float, attempts: int) -> LLMEndpointError:
        tries = f" in {attempts} attempt{'s' if attempts != 1 else ''}" if attempts else ""
        return LLMEndpointError(
            f"The LLM endpoint {self.url} did not answer within {budget_s:g} s{tries}; check that the server is "
            f"up and model {self.model!r} is loaded, or raise the timeout (--timeout-s).", self.url, attempts=attempts)

    def complete(self, prompt: str, deadline: Optional[float] = None, budget_s: Optional[float] = None) -> str:
        """One sampled completion of ``prompt`` (the text of ``choices[0].message.content``), finished before
        ``deadline`` (``time.monotonic()``; default ``timeout_s`` from now). ``budget_s`` is the whole
        deadline's length, for the message."""
        if deadline is None:
            deadline, budget_s = time.monotonic() + self.timeout_s, self.timeout_s
        budget_s = self.timeout_s if budget_s is None else budget_s
        attempts = self.max_retries + 1
        last: Tuple[str, Optional[int], str] = ("", None, "")  # kind, status, detail
        made = 0
        for attempt in range(attempts):
            if attempt:
                delay = self.retry_backoff_s * 2 ** (attempt - 1)
                if time.monotonic() + delay >= deadline:
                    break
                self.retries += 1
                self._sleep(delay)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise self._timed_out(budget_s, made)
            self.requests += 1
            made += 1
            guard = self._deadline = _Deadline(remaining)
            try:
                with self._opener.open(self._request(prompt), timeout=remaining) as response:
                    payload = response.read()
            except urllib.error.HTTPError as err:
                try:
                    message = _server_message(err.read())
                except Exception:  # noqa: BLE001 - the body is only for the message
                    message = err.reason or "no message"
                finally:
                    err.close()
                if err.code == 429 or err.code >= 500:
                    last = ("status", err.code, message)
                    continue
                hint = _HINTS.get(err.code, "check the base URL, the model name {model!r} and the API key")
                raise LLMEndpointError(
                    f"The LLM endpoint {self.url} answered HTTP {err.code} ({message}); {hint.format(model=self.model)}.",
                    self.url, status=err.code, attempts=attempt + 1,
                ) from None
            except (urllib.error.URLError, OSError, http.client.HTTPException) as err:
                if guard.expired or time.monotonic() >= deadline:
                    raise self._timed_out(budget_s, made) from None
                reason = err.reason if isinstance(err, urllib.error.URLError) else err
                if isinstance(reason, TimeoutError):
                    raise self._timed_out(budget_s, made) from None
                if "CERTIFICATE" in str(reason).upper():
                    raise LLMEndpointError(
                        f"The TLS certificate of the LLM endpoint {self.url} was rejected ({reason}); check the "
                        f"base URL or the system's CA certificates.", self.url, attempts=attempt + 1,
                    ) from None
                if isinstance(reason, OSError) and reason.strerror:
                    detail = str(reason.strerror)
                elif isinstance(err, urllib.error.URLError):
                    detail = str(reason)
                else:  # reset, incomplete read, bad status line
                    detail = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
                last = ("connection", None, detail)
                continue
            finally:
                guard.cancel()
                self._deadline = None
            if guard.expired:  # the answer was cut off at the deadline (a trickled header ends "complete")
                raise self._timed_out(budget_s, made)
            return self._parse(payload, attempt + 1)

        kind, status, detail = last
        tries = f"{made} attempt{'s' if made != 1 else ''}"
        if kind == "status":
            what = "the API key's rate limit or quota" if status == 429 else "the server's logs"
            message = (f"The LLM endpoint {self.url} still answered HTTP {status} ({detail}) after {tries}; "
                       f"check {what} and try again later.")
        else:
            message = (f"Could not connect to the LLM endpoint {self.url} ({detail}) in {tries}; "
                       f"check that the server is running and the base URL (OPENAI_BASE_URL or --base-url).")
        raise LLMEndpointError(message, self.url, status=status, attempts=made)

    def _parse(self, payload: bytes, attempts: int) -> str:
        try:
            return _completion_text(json.loads(payload.decode("utf-8")))
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            start = " ".join(payload[:80].decode("utf-8", errors="replace").split())
            raise LLMEndpointError(
                f"The LLM endpoint {self.url} answered with something that is not an OpenAI chat completion "
                f"({start!r}...); check that the base URL points to an OpenAI-compatible API.",
                self.url, attempts=attempts,
            ) from None


