"""Bounded error messages: what an answer quotes of a request is capped.

A message that names a bad value (a series name, a text sample) or that MLflow prefixes with
its rendering of the input (``Failed to predict data '<input>'. Error: <the model's
message>``) is as long as the request made it. :func:`shorten` keeps the beginning and the
end of such a message (the end is where MLflow puts the model's own message) and says how
many characters it left out. :func:`reason_first` turns MLflow's prefix around, so that
an answer begins with the reason. A light module (standard library only): the served model
carries it (``artifact.SERVED_SOURCES``) and the request guard of ``serving.serve`` uses it.
"""

from __future__ import annotations

# The served model's own messages (``StepInputError``) are cut to this many characters.
MAX_MESSAGE_CHARS = 500
# How MLflow's scoring server wraps the message of the model's MlflowException.
_MLFLOW_PREFIX, _MLFLOW_ERROR = "Failed to predict data '", "'. \nError: "


def reason_first(message: str) -> str:
    """MLflow's ``Failed to predict data '<input>'. \nError: <reason>`` as
    ``<reason> (input as MLflow read it: <input>)``; any other message unchanged."""
    if not message.startswith(_MLFLOW_PREFIX) or _MLFLOW_ERROR not in message:
        return message
    data, _, reason = message[len(_MLFLOW_PREFIX):].rpartition(_MLFLOW_ERROR)
    return f"{reason.strip()} (input as MLflow read it: {data.strip()})"


def shorten(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``text`` if it has at most ``limit`` characters; otherwise its first and last
    characters around ``" ... [L characters, N left out] ... "``, at most ``limit`` characters in
    all (only the beginning when ``limit`` is too small for the marker)."""
    if len(text) <= limit:
        return text
    marker = f" ... [{len(text)} characters, {{}} left out] ... "
    kept = limit - len(marker.format(len(text)))
    if kept < 2:
        return text[:max(limit, 0)]
    head, tail = kept - kept // 2, kept // 2
    return text[:head] + marker.format(len(text) - head - tail) + text[len(text) - tail:]
