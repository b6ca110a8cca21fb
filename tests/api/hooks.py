"""schemathesis hooks for swarmloc's OpenAPI document (tests/api/run.sh).

The document states every rule of the API that a JSON schema can state. A few rules depend on the
server's state, or relate two parts of a request, so no schema can rule them out; the document
lists their reasons in `x-swarmloc-beyond-schema-reasons` (the time window of the server's clock,
a node not declared, a position outside the site, a batch id used before, ...). Two hooks follow
from that, and nothing else is changed:

- `before_load_schema` and `map_case`: the ids of declared nodes (`x-swarmloc-declared-node`)
  become an enum of the nodes declared before the run, and every time of a batch (`t`, `until`,
  numbers that the schema leaves unbounded because the window is relative to the server's clock,
  `x-swarmloc-time-window`) is moved into the last minute of the server's clock, as a node's
  clock would give it, with `until` not before the batch's items. The schema does not bound
  these numbers, so moving them keeps a valid case valid and an invalid one invalid; most
  generated batches are then ones the server must accept; likewise a valid batch id is made
  unique to the run (a batch id used before answers as the first batch under it);
- `filter_failure`: a "schema-valid request rejected" failure is dropped only when the answer is
  a 422 whose every problem has one of the listed reasons. A 422 with any other reason — a rule
  the schema should have stated — fails the run.
"""

import atexit
import collections
import json
import os
import time
import urllib.request

import schemathesis

BASE = os.environ["SWARMLOC_API"]
BEYOND = set()
WINDOW = {}
# What was dropped, by operation and reasons: written to $SWARMLOC_API_DROPPED at the end.
DROPPED = collections.Counter()


@atexit.register
def _report():
    path = os.environ.get("SWARMLOC_API_DROPPED")
    if path:
        with open(path, "w") as f:
            for (op, reasons), n in DROPPED.most_common():
                f.write(f"{n:6d}  {op}  {reasons}\n")


def _declared_nodes():
    req = urllib.request.Request(BASE + "/api/v1/nodes")
    token = os.environ.get("SWARMLOC_API_TOKEN")
    if token:
        req.add_header("Authorization", "Bearer " + token)
    with urllib.request.urlopen(req, timeout=10) as r:
        return [n["node"] for n in json.load(r)]


def _instantiate(v, nodes):
    if isinstance(v, dict):
        w = v.get("x-swarmloc-time-window")
        if isinstance(w, dict):
            assert "minimum" not in v and "maximum" not in v, "a time field with static bounds"
            WINDOW.update(w)
        if v.get("x-swarmloc-declared-node") is True and nodes:
            v["enum"] = nodes
        for x in v.values():
            _instantiate(x, nodes)
    elif isinstance(v, list):
        for x in v:
            _instantiate(x, nodes)


@schemathesis.hook
def before_load_schema(context, raw_schema):
    BEYOND.update(raw_schema.get("x-swarmloc-beyond-schema-reasons", []))
    assert BEYOND, "the document lists no x-swarmloc-beyond-schema-reasons"
    _instantiate(raw_schema, _declared_nodes())
    assert WINDOW, "the document marks no time field with x-swarmloc-time-window"


def _is_number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _valid_batch_id(x):
    return isinstance(x, str) and 1 <= len(x) <= 128 and all(" " <= c <= "~" for c in x)


IDS = iter(range(1 << 62))


@schemathesis.hook
def map_case(context, case):
    """Times into the window (see `_times`); and a valid batch id made unique to the run (and the
    same in the Idempotency-Key header when both are valid), since a batch id used before
    answers as the first batch under it: a valid id stays valid, an invalid one is kept."""
    body = case.body
    if isinstance(body, dict):
        _times(body)
    headers = case.headers if isinstance(case.headers, dict) else None
    key = next((k for k in (headers or {}) if k.lower() == "idempotency-key"), None)
    body_id = body.get("batch_id") if isinstance(body, dict) else None
    header_id = headers.get(key) if key else None
    fresh = f"st-{os.getpid()}-{next(IDS)}"
    if _valid_batch_id(body_id):
        body["batch_id"] = fresh
    if _valid_batch_id(header_id) and (body_id is None or _valid_batch_id(body_id)):
        headers[key] = fresh
    return case


def _times(body):
    now = time.time()
    newest = None
    for key in ("reports", "imu", "gps", "positions"):
        items = body.get(key)
        if not isinstance(items, list):
            continue
        for i, item in enumerate(items):
            if isinstance(item, dict) and _is_number(item.get("t")):
                item["t"] = now - 60.0 + 59.0 * ((i * 7919) % 1000) / 1000.0
                newest = item["t"] if newest is None else max(newest, item["t"])
    if _is_number(body.get("until")):
        body["until"] = now if newest is None else max(now, newest)


@schemathesis.hook
def filter_failure(context, failure, case, response):
    if failure.code != "ST202" or response.status_code != 422:
        return True
    try:
        details = response.json()["details"]
    except (ValueError, KeyError, TypeError):
        return True
    reasons = sorted({d.get("reason") for d in details if isinstance(d, dict)})
    keep = not details or any(r not in BEYOND for r in reasons)
    if not keep:
        DROPPED[(f"{case.method} {case.path}", ",".join(reasons))] += 1
    return keep
