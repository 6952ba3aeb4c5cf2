"""Serve a registered model with MLflow's scoring app behind a request guard.

    python -m step_viability.serving.serve -m models:/step-viability@champion \\
        -h 127.0.0.1 -p 5001 --workers 2

``mlflow models serve --env-manager local`` (MLflow 3.18) downloads the model and runs
``uvicorn mlflow.pyfunc.scoring_server.app:app``: a FastAPI app built by
``scoring_server.init(model)``, ``--workers`` uvicorn processes. This launcher builds the same
app in every uvicorn worker (:func:`app`, a factory) and wraps it in :class:`RequestGuard`,
an ASGI middleware that answers, before MLflow sees the request:

* no ``Content-Type`` → the body is treated as ``application/json`` (MLflow answers 500,
  ``'NoneType' object has no attribute 'split'``);
* a body over ``max_body_bytes`` → 413 (a declared ``Content-Length`` is checked before the
  body is read; a chunked body is counted as it arrives; the rest of an oversized body is
  read and dropped, up to :data:`DRAIN_BYTES`, so that the client can read the answer);
* JSON nested deeper than ``max_depth`` (objects and arrays) → 400 (MLflow's ``json.loads``
  raises ``RecursionError`` at about 1000 levels: 500);
* ``params`` the model does not declare in its signature → 400 (MLflow drops them with a
  log warning and answers 200);

and caps every answer with status ≥ 400 at ``max_error_bytes``: the ``message`` of a JSON
error is shortened by :func:`~step_viability.serving.messages.shorten`, which keeps its
beginning and end (MLflow quotes the input in its errors: a 30 MB body that is not JSON came
back in a 30 MB 400). Everything else (routes, formats, the model's own 400s, the request
timeout) is MLflow's. The model runs the code it carries, as under ``mlflow models serve``,
not this work tree's (:func:`forget_package_modules`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import re
import sys
import tempfile
from collections.abc import Awaitable, Callable, MutableMapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from step_viability.serving.messages import reason_first, shorten

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

PACKAGE = "step_viability"
JSON_TYPE = "application/json"
# An oversized body is read and dropped up to this many bytes before the 413 (a server
# that closes the connection on unread data makes the client's kernel reset it, and the
# client may never see the answer); beyond it the connection is closed after the answer.
DRAIN_BYTES = 64 * 2**20
# Environment of the uvicorn workers: the downloaded model and the limits (JSON).
MODEL_ENV = "STEP_VIABILITY_SERVE_MODEL"
LIMITS_ENV = "STEP_VIABILITY_SERVE_LIMITS"

_logger = logging.getLogger("uvicorn.error")  # uvicorn's general log, which it prints
# a string, or an unclosed one running to the end (linear: no retry at every later quote)
_STRING = re.compile(rb'"(?:[^"\\]|\\.)*(?:"|\\?\Z)', re.DOTALL)
_PLAIN_STRING = re.compile(rb'"[^"]*"')
_PARAMS_KEY = re.compile(rb'"params"')
# translate() deletes every byte but these: brackets, quotes and backslashes
_NOT_STRUCTURE = bytes(sorted(set(range(256)) - set(b'[]{}"\\')))
_NESTING = np.zeros(256, np.int8)
_NESTING[list(b"[{")] = 1
_NESTING[list(b"]}")] = -1
_CHUNK = 2**20  # bytes of structure per cumulative sum
# A body at least this long is checked in a worker thread, off the event loop.
_THREAD_BYTES = 2**20


@dataclass(frozen=True)
class GuardLimits:
    """What :class:`RequestGuard` accepts; the defaults are those of the documented command.

    16 MiB holds a batch of about 20 steps of the longest accepted length (10,000 samples of
    4 series); our requests nest 5 levels deep at most."""

    max_body_bytes: int = 16 * 2**20
    max_depth: int = 32
    max_error_bytes: int = 4096

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.max_error_bytes < 200:
            raise ValueError("max_error_bytes must be at least 200 (room for the message)")


def nesting_depth(body: bytes) -> int:
    """The deepest nesting of JSON arrays and objects in ``body``, brackets inside strings
    left out (an exact count for valid JSON, an estimate for anything else), without
    parsing it: about 20 µs for a step of 400 samples (33 kB), up to about 1 s for 16 MB
    made of brackets or strings."""
    structure = body.translate(None, _NOT_STRUCTURE)
    if b"\\" in structure:  # escapes: find the strings in the full text
        structure = _STRING.sub(b"", body).translate(None, _NOT_STRUCTURE)
    else:  # no escapes: a string is a quote, anything but a quote, a quote
        structure = _PLAIN_STRING.sub(b"", structure)
    depth = deepest = 0
    for start in range(0, len(structure), _CHUNK):
        chunk = np.frombuffer(structure[start:start + _CHUNK], np.uint8)
        levels = depth + np.cumsum(_NESTING[chunk], dtype=np.int64)
        deepest, depth = max(deepest, int(levels.max())), int(levels[-1])
    return deepest


def error_body(error_code: str, message: str) -> bytes:
    """A JSON error in the shape of MLflow's (``error_code``, ``message``)."""
    return json.dumps({"error_code": error_code, "message": message}).encode()


def capped_error(body: bytes, limit: int) -> bytes:
    """``body`` of an error answer in at most ``limit`` bytes: for a JSON object with a
    ``message``, the message with its reason first (:func:`~messages.reason_first`) and
    shortened (the other fields kept, unless they take more than half the limit: then only
    ``error_code``); otherwise the text shortened."""
    text = body.decode("utf-8", errors="replace")
    try:
        error = json.loads(text)
    except ValueError:
        error = None
    if isinstance(error, dict) and isinstance(error.get("message"), str):
        message = reason_first(error["message"])
        if message != error["message"]:
            error = {**error, "message": message}
            body = json.dumps(error).encode()
        if len(body) <= limit:
            return body
        if len(json.dumps({**error, "message": ""}).encode()) > limit // 2:
            error = {"error_code": error.get("error_code"), "message": ""}
        budget = limit - len(json.dumps({**error, "message": ""}).encode())
        while budget > 0:
            out = json.dumps({**error, "message": shorten(message, budget)}).encode()
            if len(out) <= limit:
                return out
            budget -= len(out) - limit  # JSON escapes take more bytes than characters
        text = message
    elif len(body) <= limit:
        return body
    for budget in range(limit, 0, -max(limit // 8, 1)):
        out = shorten(text, budget).encode()
        if len(out) <= limit:
            return out
    return b""


class RequestGuard:
    """ASGI middleware in front of MLflow's scoring app (module docstring): ``limits`` and
    the ``params`` names the model declares."""

    def __init__(self, app: ASGIApp, limits: GuardLimits = GuardLimits(),
                 params: frozenset[str] = frozenset()) -> None:
        self.app = app
        self.limits = limits
        self.params = params

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        send = self._capping(send)
        if scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        headers = {k.lower(): v for k, v in scope["headers"]}
        if b"content-type" not in headers:
            scope = {**scope, "headers": [*scope["headers"],
                                          (b"content-type", JSON_TYPE.encode())]}
        body = await self._body(headers, receive)
        if body is None:
            await self._answer(send, 413, error_body(
                "RESOURCE_LIMIT_EXCEEDED", f"request body larger than "
                f"{self.limits.max_body_bytes} bytes"))
            return
        mime = headers.get(b"content-type", JSON_TYPE.encode()).split(b";")[0].strip()
        problem = None
        if mime.lower() == JSON_TYPE.encode():
            problem = (self._json_problem(body) if len(body) < _THREAD_BYTES
                       else await asyncio.to_thread(self._json_problem, body))
        if problem is not None:
            await self._answer(send, 400, error_body(*problem))
            return
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()  # http.disconnect
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)

    async def _body(self, headers: dict[bytes, bytes], receive: Receive) -> bytes | None:
        """The request body, or None when it is over the limit (then drained, see
        :data:`DRAIN_BYTES`, unless the client waits for ``100 Continue``)."""
        limit = self.limits.max_body_bytes
        declared = headers.get(b"content-length", b"").strip()
        if declared.isdigit() and int(declared) > limit:
            if headers.get(b"expect", b"").lower() != b"100-continue":
                await _drain(receive, DRAIN_BYTES)
            return None
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return b"".join(chunks)  # disconnected: MLflow's app sees what came
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await _drain(receive, DRAIN_BYTES - size)
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    def _json_problem(self, body: bytes) -> tuple[str, str] | None:
        """(error code, message) when a JSON body is not UTF-8 (MLflow would decode UTF-16
        and UTF-32, which the byte checks cannot read), nests too deep or names undeclared
        params; None otherwise (and for a body that is not JSON: MLflow answers it)."""
        encoding = json.detect_encoding(body)
        if encoding not in ("utf-8", "utf-8-sig"):  # the checks below read UTF-8 bytes
            return ("BAD_REQUEST", f"a JSON body in {encoding}; send UTF-8")
        depth = nesting_depth(body)
        if depth > self.limits.max_depth:
            return ("BAD_REQUEST", f"JSON nested {depth} levels deep; at most "
                    f"{self.limits.max_depth} are accepted (a request nests 5 at most)")
        if b"\\" not in body and not _PARAMS_KEY.search(body):  # no params: no need to parse
            return None
        try:
            request = json.loads(body)
        except ValueError:
            return None
        if not isinstance(request, dict) or "params" not in request:
            return None
        params = request["params"]
        if not isinstance(params, dict):
            return ("INVALID_PARAMETER_VALUE", "params must be a JSON object, got "
                    f"{type(params).__name__}")
        unknown = sorted(set(params) - self.params)
        if unknown:
            accepted = f"the model accepts {sorted(self.params)}" if self.params else \
                "the model accepts none"
            return ("INVALID_PARAMETER_VALUE", shorten(f"unknown params {unknown}; {accepted}"))
        return None

    def _capping(self, send: Send) -> Send:
        """``send`` with the body of every answer of status ≥ 400 capped (:func:`capped_error`),
        its ``content-length`` rewritten."""
        limit = self.limits.max_error_bytes
        start: Message | None = None
        chunks: list[bytes] = []

        async def capped(message: Message) -> None:
            nonlocal start
            if message["type"] == "http.response.start" and message["status"] >= 400:
                start = message
                return
            if start is None or message["type"] != "http.response.body":
                await send(message)
                return
            chunks.append(message.get("body", b""))
            if message.get("more_body", False):
                return
            body = capped_error(b"".join(chunks), limit)
            headers = [(k, v) for k, v in start.get("headers", [])
                       if k.lower() != b"content-length"]
            await send({**start, "headers": [*headers,
                                             (b"content-length", str(len(body)).encode())]})
            await send({"type": "http.response.body", "body": body, "more_body": False})

        return capped

    @staticmethod
    async def _answer(send: Send, status: int, body: bytes) -> None:
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", JSON_TYPE.encode()),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body, "more_body": False})


async def _drain(receive: Receive, budget: int) -> None:
    """Read and drop the rest of a request body, at most ``budget`` more bytes."""
    while budget > 0:
        message = await receive()
        if message["type"] != "http.request":
            return
        budget -= len(message.get("body", b""))
        if not message.get("more_body", False):
            return


def forget_package_modules() -> None:
    """Drop this package (``step_viability`` and its submodules) from ``sys.modules``.

    A model logged with ``code_paths`` imports ``step_viability.*`` from the copy it carries,
    which MLflow puts first on ``sys.path`` when loading it; a process that has already
    imported the package (this launcher, a benchmark) would hand the model this work tree's
    modules instead, which need not match the model's artifact. After this call the model
    imports its own copy; objects already imported (the guard) keep working."""
    for name in [n for n in sys.modules
                 if n == PACKAGE or n.startswith(f"{PACKAGE}.")]:
        del sys.modules[name]


def app() -> RequestGuard:
    """The uvicorn factory, run in every worker: MLflow's scoring app of the model in
    ``$STEP_VIABILITY_SERVE_MODEL`` (a local directory, loaded with the code it carries, see
    :func:`forget_package_modules`) behind the guard with the limits of
    ``$STEP_VIABILITY_SERVE_LIMITS``; the params the guard lets through are those of the
    model's signature."""
    from mlflow.pyfunc import scoring_server

    forget_package_modules()
    model = scoring_server.load_model_with_mlflow_config(os.environ[MODEL_ENV])
    package = sys.modules.get(PACKAGE)
    _logger.info("serving %s, package %s from %s", os.environ[MODEL_ENV], PACKAGE,
                 getattr(package, "__file__", "(not imported)"))
    schema = model.metadata.get_params_schema()
    params = frozenset(p.name for p in schema.params) if schema is not None else frozenset()
    limits = GuardLimits(**json.loads(os.environ.get(LIMITS_ENV, "{}")))
    return RequestGuard(scoring_server.init(model), limits, params)


def main(argv: Sequence[str] | None = None) -> None:
    """Download the model (``-m``, any MLflow model URI), then serve it with uvicorn."""
    from mlflow.artifacts import download_artifacts
    from mlflow.environment_variables import MLFLOW_SCORING_SERVER_REQUEST_TIMEOUT

    defaults = GuardLimits()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], add_help=False)
    parser.add_argument("--help", action="help", help="show this message and exit")
    parser.add_argument("-m", "--model-uri", required=True,
                        help="e.g. models:/step-viability@champion")
    parser.add_argument("-h", "--host", default="127.0.0.1")
    parser.add_argument("-p", "--port", type=int, default=5000)
    parser.add_argument("-w", "--workers", type=int, default=1,
                        help="uvicorn worker processes (docs/serving.md)")
    parser.add_argument("-t", "--timeout", type=int,
                        default=MLFLOW_SCORING_SERVER_REQUEST_TIMEOUT.get(),
                        help="seconds per request before MLflow answers 504")
    parser.add_argument("--max-body-bytes", type=int, default=defaults.max_body_bytes)
    parser.add_argument("--max-depth", type=int, default=defaults.max_depth)
    parser.add_argument("--max-error-bytes", type=int, default=defaults.max_error_bytes)
    args = parser.parse_args(argv)
    try:
        limits = GuardLimits(args.max_body_bytes, args.max_depth, args.max_error_bytes)
    except ValueError as error:
        parser.error(str(error))

    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    from step_viability.serving.registry import missing_model

    problem = missing_model(MlflowClient(), args.model_uri)
    if problem is not None:  # one line naming the store's aliases, not MLflow's traceback
        parser.exit(2, f"error: cannot serve {problem}\n")

    import uvicorn

    with tempfile.TemporaryDirectory(prefix="step-viability-serve-") as directory:
        try:
            local = download_artifacts(artifact_uri=args.model_uri, dst_path=directory)
        except MlflowException as error:
            first = error.message.strip().splitlines()[0] if error.message.strip() else ""
            parser.exit(2, f"error: cannot serve {args.model_uri}: {first}\n")
        os.environ[MODEL_ENV] = local
        os.environ[LIMITS_ENV] = json.dumps(asdict(limits))
        os.environ[MLFLOW_SCORING_SERVER_REQUEST_TIMEOUT.name] = str(args.timeout)
        uvicorn.run("step_viability.serving.serve:app", factory=True, host=args.host,
                    port=args.port, workers=args.workers)


if __name__ == "__main__":
    main()
