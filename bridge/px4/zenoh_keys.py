"""PX4's Zenoh key expressions, for both generations of its Zenoh module (docs/px4.md, "Zenoh keys").

PX4 maps uORB topics to Zenoh with CSV lines in its rootfs ``zenoh/pub.csv`` (PX4 → Zenoh) and
``zenoh/sub.csv`` (Zenoh → PX4). What key a line gives depends on the generation:

- ``plain`` (PX4 main of 2025-07): the key is the CSV topic verbatim, no attachment. Shipped:
  ``rt/fmu/{in,out}/<topic>;<topic>`` (``sitl_models/px4/zenoh-2025-07/``).
- ``rmw`` (PX4 v1.17 and later, "PX4 ROS 2 rmw_zenoh"): ``<ZENOH_DOMAIN_ID><CSV topic>/
  px4_msgs::msg::dds_::<Type>_/RIHS01_<sha256>``, the domain glued on without '/', the type hash
  from the build's type description (``uORB/idl/px4/msg/<Type>.json``), so it changes whenever PX4
  changes a message; each sample carries a 33-byte rmw attachment. PX4 declares a liveliness token
  per topic, ``@ros2_lv/<domain>/<zid>/0/11/<MP|MS>/%/%/px4_<guid>/<topic, '/' as '%'>/<type>/
  <hash>/::,7:,:,:,,`` (MP: it publishes, MS: it subscribes). Shipped CSVs use ROS 2's form
  ``/fmu/{in,out}/<topic>;<topic>;0`` (keys ``0/fmu/in/…``), the ``;0`` because a subscriber line
  without an instance publishes on a *new* uORB instance, which PX4's allocator and commander do
  not read (``sitl_models/px4/zenoh-v1.17/``).
- ``humble``: the rmw form with the hash ``TypeHashNotSupported`` (ROS 2 Humble's rmw_zenoh).

The hashes are never tabled here: they come from the user's PX4, from its liveliness tokens
(:class:`KeyDiscovery`) or from its build's type descriptions (:func:`hashes_from_build`).
PX4's output topics are received under one wildcard, :data:`TELEMETRY_SELECTOR`, that matches
both generations' keys (``rt/fmu/out/<t>`` and ``0/fmu/out/<t>/<type>/<hash>``).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.zenoh.ros2 import HUMBLE_HASH
from thex_sitl.errors import InputError

SCHEMES = ("auto", "plain", "rmw", "humble")
MSG_PREFIX = "px4_msgs::msg::dds_::"
LIVELINESS_SELECTOR = "@ros2_lv/**"
TELEMETRY_SELECTOR = "*/fmu/out/**"  # 'rt' (2025-07 CSVs) or the domain id is the first chunk
PLAIN_IN, PLAIN_OUT = "rt/fmu/in/", "rt/fmu/out/"
RMW_IN, RMW_OUT = "/fmu/in/", "/fmu/out/"
# A key problem is reported this long (wall time) after PX4 was first seen on Zenoh
MISMATCH_AFTER_S = 3.0


class ZenohKeyError(InputError):
    """PX4's Zenoh keys and ours cannot meet (the options or the PX4 build do not match); the
    message names what PX4 declared."""


def type_name(topic: str) -> str:
    """PX4's message type of a uORB topic of the same name, camel case (``toCamelCase``)."""
    return "".join(part[:1].upper() + part[1:] for part in topic.split("_") if part)


def rmw_key(domain: int, csv_topic: str, topic: str, type_hash: str) -> str:
    """The data key PX4 v1.17+ declares for a CSV line ``csv_topic;topic``."""
    return f"{domain}{csv_topic}/{MSG_PREFIX}{type_name(topic)}_/{type_hash}"


def topic_of_key(key: str) -> str | None:
    """The uORB topic of one of PX4's output keys (either generation), else None."""
    chunks = key.split("/")
    if len(chunks) < 4 or chunks[1] != "fmu" or chunks[2] != "out":
        return None
    if len(chunks) == 4:
        return chunks[3]  # plain: rt/fmu/out/<topic>
    if len(chunks) == 6 and chunks[4].startswith(MSG_PREFIX):
        return chunks[3]
    return None


def scheme_of_key(key: str) -> str:
    chunks = key.split("/")
    if len(chunks) >= 6 and chunks[-2].startswith(MSG_PREFIX):
        return "humble" if chunks[-1] == HUMBLE_HASH else "rmw"
    return "plain"


@dataclass(frozen=True)
class Token:
    """One of PX4's rmw_zenoh liveliness tokens, decoded."""

    domain: int
    entity: str  # "MP" PX4 publishes, "MS" PX4 subscribes
    csv_topic: str  # as in PX4's CSV, e.g. "/fmu/in/actuator_motors"
    type: str  # "px4_msgs::msg::dds_::ActuatorMotors_"
    type_hash: str  # "RIHS01_<64 hex>" or "TypeHashNotSupported"

    @property
    def topic(self) -> str:
        return self.csv_topic.rsplit("/", 1)[-1]

    @property
    def data_key(self) -> str:
        return f"{self.domain}{self.csv_topic}/{self.type}/{self.type_hash}"


def parse_token(key: str) -> Token | None:
    """``@ros2_lv/<domain>/<zid>/0/11/<MP|MS>/%/%/<node>/<topic>/<type>/<hash>/<qos>`` → Token."""
    c = key.split("/")
    if len(c) < 12 or c[0] != "@ros2_lv" or c[5] not in ("MP", "MS"):
        return None
    try:
        domain = int(c[1])
    except ValueError:
        return None
    return Token(domain, c[5], c[9].replace("%", "/"), c[10], c[11])


def hashes_from_build(path: str | Path) -> dict[str, str]:
    """``{Type: "RIHS01_…"}`` from a PX4 build's type descriptions: ``path`` is the build
    directory (``build/px4_sitl_zenoh``) or the folder of the ``<Type>.json`` files."""
    p = Path(path)
    for cand in (p / "uORB" / "idl" / "px4" / "msg", p / "msg", p):  # a build has other .json
        out: dict[str, str] = {}
        for f in sorted(cand.glob("*.json")) if cand.is_dir() else []:
            try:
                h = json.loads(f.read_text())["type_hashes"][0]["hash_string"]
            except (OSError, ValueError, KeyError, IndexError, TypeError):
                continue
            if isinstance(h, str) and h.startswith("RIHS01_"):
                out[f.stem] = h
        if out:
            return out
    raise ZenohKeyError(
        f"--px4-type-hashes {path}: no <Type>.json type descriptions there "
        "(a PX4 v1.17+ build has them in uORB/idl/px4/msg/)"
    )


@dataclass(frozen=True)
class Px4Keys:
    """The keys this side publishes PX4's inputs on, per uORB topic, and their scheme."""

    scheme: str
    inputs: dict[str, str]

    @classmethod
    def plain(
        cls, topics: tuple[str, ...], prefix: str = PLAIN_IN, optional: tuple[str, ...] = ()
    ) -> Px4Keys:
        """2025-07 keys; ``optional`` topics too (a key nobody subscribes to costs nothing)."""
        return cls("plain", {t: prefix + t for t in (*topics, *optional)})

    @classmethod
    def from_hashes(
        cls,
        topics: tuple[str, ...],
        hashes: dict[str, str] | None,
        domain: int = 0,
        prefix: str = RMW_IN,
        optional: tuple[str, ...] = (),
    ) -> Px4Keys:
        """rmw keys from type hashes (``None``: the Humble form, no hash); ``optional`` topics
        where a hash is known."""
        missing = [type_name(t) for t in topics if hashes is not None and type_name(t) not in hashes]
        if missing:
            raise ZenohKeyError(
                f"no type hash for {', '.join(missing)} in the PX4 build's type "
                "descriptions (--px4-type-hashes)"
            )
        scheme = "humble" if hashes is None else "rmw"
        known = [t for t in optional if hashes is None or type_name(t) in hashes]
        return cls(
            scheme,
            {
                t: rmw_key(domain, prefix + t, t, HUMBLE_HASH if hashes is None else hashes[type_name(t)])
                for t in (*topics, *known)
            },
        )


class KeyDiscovery:
    """What PX4 declares and publishes on a session: its liveliness tokens and the keys of its
    samples, from which the keys to publish its inputs on are resolved (:meth:`resolve`), and a
    scheme that does not fit is reported naming PX4's keys (:meth:`problem`)."""

    def __init__(
        self,
        session: Any,
        scheme: str,
        topics: tuple[str, ...],
        hashes: dict[str, str] | None = None,
        domain: int | None = None,
        optional: tuple[str, ...] = (),
    ) -> None:
        if scheme not in SCHEMES:
            raise ZenohKeyError(f"--px4-keys: one of {', '.join(SCHEMES)}; got {scheme!r}")
        import zenoh

        self.scheme = scheme
        self.topics = topics
        self.optional = optional  # published where PX4 subscribes, not needed to resolve
        self.hashes = hashes
        self.domain = domain
        self._lock = threading.Lock()
        self.tokens: dict[str, Token] = {}
        self.foreign: list[str] = []  # keys of remote samples that are not our telemetry
        self.telemetry_keys: dict[str, str] = {}  # topic → key, from matching samples
        self.first_seen: float | None = None
        self._keys: Px4Keys | None = None
        self.settled = False
        self._lv = session.liveliness().declare_subscriber(LIVELINESS_SELECTOR, self._on_token, history=True)
        # every remote key, until resolved: what PX4 publishes when nothing matches
        self._any = session.declare_subscriber("**", self._on_any, allowed_origin=zenoh.Locality.REMOTE)

    def _seen(self) -> None:
        if self.first_seen is None:
            self.first_seen = time.monotonic()

    def _on_token(self, sample: Any) -> None:
        tok = parse_token(str(sample.key_expr))
        with self._lock:
            self._seen()
            if tok is not None and str(sample.kind) != "SampleKind.DELETE":
                self.tokens[tok.data_key] = tok

    def _on_any(self, sample: Any) -> None:
        if self.settled:
            return
        key = str(sample.key_expr)
        with self._lock:
            self._seen()
            topic = topic_of_key(key)
            if topic is not None:
                self.telemetry_keys.setdefault(topic, key)
            elif key not in self.foreign and len(self.foreign) < 32:
                self.foreign.append(key)

    def note_telemetry(self, key: str) -> None:
        """A telemetry sample's key (from the telemetry subscriber, which sees PX4 first: a
        command sent on its first sample must not wait for this session's wildcard callback)."""
        if self.settled:
            return
        topic = topic_of_key(key)
        if topic is None:
            return
        with self._lock:
            self._seen()
            self.telemetry_keys.setdefault(topic, key)

    # ------------------------------------------------------------------ resolution
    def _subscribed(self) -> dict[str, Token]:
        return {
            t.topic: t
            for t in self.tokens.values()
            if t.entity == "MS" and (self.domain is None or t.domain == self.domain)
        }

    def _evidence(self) -> tuple[dict[str, Token], set[str], set[int]]:
        with self._lock:
            subs = self._subscribed()
            keys = list(self.telemetry_keys.values())
        schemes = {scheme_of_key(k) for k in keys}
        domains = {
            int(k.split("/")[0]) for k in keys if scheme_of_key(k) != "plain" and k.split("/")[0].isdigit()
        }
        return subs, schemes, domains

    def resolve(self) -> Px4Keys | None:
        """The keys of PX4's inputs: at once for an explicit scheme (``plain``; ``rmw`` with
        type hashes; ``humble``), for ``auto`` (or ``rmw`` without hashes) once PX4 has shown
        which scheme it speaks (its tokens, else its samples' keys); None before."""
        if self._keys is not None:
            return self._keys
        domain = self.domain if self.domain is not None else 0
        keys: Px4Keys | None = None
        opt = self.optional
        if self.scheme == "plain":
            keys = Px4Keys.plain(self.topics, optional=opt)
        elif self.scheme == "humble":
            keys = Px4Keys.from_hashes(self.topics, None, domain, optional=opt)
        elif self.scheme == "rmw" and self.hashes is not None:
            keys = Px4Keys.from_hashes(self.topics, self.hashes, domain, optional=opt)
        else:  # auto, or rmw learning its hashes from PX4's tokens
            subs, schemes, domains = self._evidence()
            if subs and all(t in subs for t in self.topics):
                kinds = {"humble" if subs[t].type_hash == HUMBLE_HASH else "rmw" for t in self.topics}
                keys = Px4Keys(
                    kinds.pop() if len(kinds) == 1 else "rmw",
                    {t: subs[t].data_key for t in (*self.topics, *opt) if t in subs},
                )
            elif self.scheme == "auto" and schemes == {"plain"} and not subs:
                keys = Px4Keys.plain(self.topics, optional=opt)
            elif schemes == {"humble"} and not subs:
                keys = Px4Keys.from_hashes(self.topics, None, min(domains, default=domain), optional=opt)
            elif schemes == {"rmw"} and not subs and self.hashes is not None:
                keys = Px4Keys.from_hashes(
                    self.topics, self.hashes, min(domains, default=domain), optional=opt
                )
        if keys is not None:
            self._keys = keys
        return keys

    def _contradicted(self, keys: Px4Keys) -> bool:
        """PX4 has shown keys other than ours: its subscriptions or its samples' scheme."""
        subs, schemes, _ = self._evidence()
        if subs and any(t in subs and subs[t].data_key != keys.inputs[t] for t in self.topics):
            return True
        if self.tokens and not subs:
            return False  # tokens of other topics only: nothing to compare
        theirs = {"humble" if s == "humble" else s for s in schemes}
        return bool(theirs) and keys.scheme not in theirs

    def problem(self, now: float | None = None) -> str | None:
        """One line when PX4 has been on the session for :data:`MISMATCH_AFTER_S` and its keys
        do not meet ours; None while they do or PX4 has not shown up."""
        if self.settled:
            return None
        now = time.monotonic() if now is None else now
        if self.first_seen is None or now - self.first_seen < MISMATCH_AFTER_S:
            return None
        keys = self.resolve()
        if keys is not None and not self._contradicted(keys):
            self.settle()
            return None
        with self._lock:
            declared = sorted({t.data_key for t in self.tokens.values()})
            published = sorted(set(self.telemetry_keys.values()) | set(self.foreign))
            subs = self._subscribed()
        missing = [t for t in self.topics if t not in subs]
        hint = {
            "plain": "PX4 main of 2025-07 keys, rt/fmu/in/<topic>",
            "rmw": "PX4 v1.17+ rmw_zenoh keys",
            "humble": "rmw_zenoh keys without type hash",
            "auto": "either generation's keys",
        }[self.scheme]
        what = "; ".join(_short(k) for k in (declared or published)[:8]) or "nothing we can read"
        tail = ""
        if declared and missing and keys is None:
            tail = f" (no subscription to {', '.join(missing)}: add them to PX4's zenoh/sub.csv)"
        elif not declared and keys is None and any(scheme_of_key(k) != "plain" for k in published):
            tail = " (rmw keys, no liveliness tokens: give --px4-type-hashes <PX4 build dir>)"
        return (
            f"PX4 is on Zenoh but its keys do not match --px4-keys {self.scheme} ({hint}): "
            f"PX4 declared {what}{tail}"
        )

    def settle(self) -> None:
        """Stop recording remote keys (resolved); the subscriber stays declared and its callback
        returns at once (no declaration traffic towards PX4 mid-flight)."""
        self.settled = True

    def close(self) -> None:
        for s in (self._lv, self._any):
            try:
                s.undeclare()
            except Exception:
                pass


def _short(key: str) -> str:
    """A key with its 64-hex hash cut to 8 digits (readable in one line)."""
    head, sep, h = key.rpartition("/RIHS01_")
    return f"{head}{sep}{h[:8]}…" if sep else key
