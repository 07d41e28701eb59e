"""Message authentication: per-run link keys, tagged messages, replay protection.

Why: anyone who can join the ROS domain could steer a robot, fake a result or push a policy,
and SROS2 / DDS Security is not available (the PyPI Fast DDS is built without it).  So every
message our nodes publish carries an `Auth` block: the sender's identity, the launch's run id,
a per-sender sequence number, the receivers it is meant for and, for each receiver, an
HMAC-SHA256 keyed with the key of that sender <-> receiver link, over the message's bytes as
they travel: the sender serialises the message once (CDR) with a random placeholder for the
tags (the last field; the serialiser's slack after it is dropped), computes the tags over every byte
before them, writes them in and publishes those bytes
(`Publisher.publish(bytes)`); receivers subscribe raw, so they check exactly the bytes that
were sent (re-serialising would not do: CDR alignment padding is not zeroed by the
serialiser).  Receivers check the run, that this sender may publish on this topic, their own
tag, and that the sequence number grows.

Why HMAC with per-link keys and not Ed25519 signatures (which the first version used): by
measurement (`hrmr bench ros --auth both`, `hrmr bench auth`), verifying a signature costs
~220 us and a 20-robot step verifies ~180 messages, a third of the step; an HMAC costs ~6 us.
Per-link keys keep what signatures gave: a node holds only the keys of its own links, so a
stolen robot key lets an insider forge that robot's messages (and messages addressed to that
robot only), never the simulator's to another robot or another robot's commands.

Keyring (`hrmr launch` makes one per run, or the user provides one for remote robots): a
folder with `public.json` (a default run id and the identities), `master.key` (the secret the
link keys are derived from, with HKDF: only the launcher and `hrmr bag verify` read it) and
one `<identity>.key` per node holding that node's link keys; every key file has mode 0600.
A robot on another machine needs `public.json` and its own `robot_<i>.key` only.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

PUBLIC_FILE = "public.json"
MASTER_FILE = "master.key"
TAG_BYTES = 32  # HMAC-SHA256
MAX_SLACK = 64  # seen: up to 16; what follows the tags is never read, so the margin is free
_DIGEST = hashlib.sha256

class KeyringError(ValueError):
    """A keyring that cannot be used; the message names the file and the problem."""


def _write_private(path: Path, data: bytes) -> None:
    """Write `data` readable by the owner only, atomically (temporary file, then rename)."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


_KEYED: dict[bytes, hmac.HMAC] = {}
"""an HMAC already keyed with each link key seen: copying it skips the key set-up, which is
more than half of a tag's cost for our message sizes (`hrmr bench auth`)"""


def _tag(key: bytes, body: bytes) -> bytes:
    """HMAC-SHA256(key, body), the same bytes as `hmac.digest(key, body, sha256)`."""
    keyed = _KEYED.get(key)
    if keyed is None:
        keyed = _KEYED[key] = hmac.new(key, digestmod=_DIGEST)
    mac = keyed.copy()
    mac.update(body)
    return mac.digest()


def link_key(master: bytes, a: str, b: str) -> bytes:
    """The key of the link between identities a and b (the same both ways), derived from the
    run's master secret with HKDF-SHA256 (the `cryptography` package)."""
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.kdf.hkdf import HKDF

    first, second = sorted((a, b))
    info = f"hrmr-navi link {first} {second}".encode()
    return HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=info).derive(master)


def create_keyring(folder: Path, identities: list[str]) -> Path:
    """A new keyring for one run: a master secret, and per identity the keys of its links."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    master = secrets.token_bytes(32)
    _write_private(folder / MASTER_FILE, master.hex().encode())
    for identity in identities:
        links = {peer: link_key(master, identity, peer).hex()
                 for peer in identities if peer != identity}
        _write_private(folder / f"{identity}.key",
                       json.dumps({"identity": identity, "links": links}).encode())
    tmp = folder / (PUBLIC_FILE + ".tmp")
    tmp.write_text(json.dumps({"run_id": secrets.randbits(63), "identities": identities},
                              indent=1))
    os.replace(tmp, folder / PUBLIC_FILE)
    return folder


def _read_private(path: Path) -> str:
    try:
        if path.stat().st_mode & 0o077:
            raise KeyringError(f"keyring {path}: readable by others (chmod 600 it)")
        return path.read_text()
    except OSError as err:
        raise KeyringError(f"keyring {path}: cannot read it ({err.strerror})") from None


@dataclass
class Keyring:
    """The run id and identities; this node's link keys, or the master secret (which gives
    every link's key) for the launcher and `hrmr bag verify`."""

    run_id: int
    identities: list[str]
    identity: str | None = None
    links: dict = field(default_factory=dict)
    master: bytes | None = None

    @classmethod
    def load(cls, folder: Path, identity: str | None = None,
             master: bool = True) -> Keyring:
        """`identity` None: the whole keyring (its master secret; only the public part
        when `master` is False)."""
        folder = Path(folder)
        try:
            data = json.loads((folder / PUBLIC_FILE).read_text())
            run_id = int(data["run_id"])
            identities = [str(i) for i in data["identities"]]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise KeyringError(f"keyring {folder}: cannot read {PUBLIC_FILE} ({err})") from None
        if identity is None and not master:
            return cls(run_id, identities)
        if identity is None:
            try:
                master = bytes.fromhex(_read_private(folder / MASTER_FILE).strip())
            except ValueError as err:
                raise KeyringError(f"keyring {folder / MASTER_FILE}: not a key ({err})") from None
            return cls(run_id, identities, None, {}, master)
        if identity not in identities:
            raise KeyringError(f"keyring {folder}: no identity {identity}")
        path = folder / f"{identity}.key"
        try:
            data = json.loads(_read_private(path))
            links = {str(peer): bytes.fromhex(key) for peer, key in data["links"].items()}
            if data["identity"] != identity or any(len(k) != 32 for k in links.values()):
                raise ValueError("wrong identity or key length")
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise KeyringError(f"keyring {path}: not a link-key file ({err})") from None
        return cls(run_id, identities, identity, links)

    def key(self, sender: str, receiver: str) -> bytes | None:
        """The key of the link sender <-> receiver, if this keyring holds it."""
        if self.master is not None:
            if sender in self.identities and receiver in self.identities:
                return link_key(self.master, sender, receiver)
            return None
        if sender == self.identity:
            return self.links.get(receiver)
        if receiver == self.identity:
            return self.links.get(sender)
        return None


class Signer:
    """Fills a message's `auth` block and tags it for its receivers: one per publishing node.

    The sequence number starts at the wall clock in ns, so a node restarted within a run
    (e.g. the trainer) continues above what receivers saw of it."""

    def __init__(self, keyring: Keyring, run_id: int = 0):
        if keyring.identity is None:
            raise KeyringError("a signer needs its node's own key file")
        self.keyring = keyring
        self.run_id = run_id or keyring.run_id
        self.seq = time.time_ns()

    def sign(self, msg, receivers: list[str]) -> bytes:
        """`msg` serialised and tagged for those of `receivers` this node has a link to: the
        bytes to publish."""
        from rclpy.serialization import serialize_message

        self.seq += 1
        links = self.keyring.links
        keys = [(r, links[r]) for r in receivers if r in links]
        room = TAG_BYTES * len(keys)
        auth = msg.auth
        auth.sender, auth.run_id, auth.seq = self.keyring.identity, self.run_id, self.seq
        auth.receivers = [r for r, _ in keys]
        placeholder = secrets.token_bytes(room)  # random: found again without doubt
        auth.tag = placeholder
        wire = serialize_message(msg)
        at = wire.rfind(placeholder) if room else len(wire)
        if at < 0 or not _is_slack(wire[at + room:]):
            raise ValueError(f"{type(msg).__name__}: its Auth block is not the message's end")
        body = wire[:at]  # the slack after the tags is dropped (rosbags refuses it)
        return body + b"".join(_tag(key, body) for _, key in keys)


def _is_slack(tail: bytes) -> bool:
    """What may follow a message's last field: slack bytes.  `serialize_message` leaves up
    to 16, not zeroed (measured over every tagged type and size); our signer drops them,
    another serialiser may not.  Deserialising ignores them, so they stay outside the tags."""
    return len(tail) <= MAX_SLACK


@dataclass
class Verifier:
    """Checks received messages; `rejected` counts what it refused, by reason.

    A node's verifier checks the tag addressed to it; a whole-keyring verifier (bag verify)
    checks every tag.  `run_id` 0 takes the keyring's; None (bag verify) accepts the run id
    of the first authentic message and then only that one."""

    keyring: Keyring
    run_id: int | None = 0
    last_seq: dict = field(default_factory=dict)
    rejected: Counter = field(default_factory=Counter)

    def __post_init__(self):
        if self.run_id == 0:
            self.run_id = self.keyring.run_id

    def check(self, msg, wire: bytes | None, allowed: str | set[str],
              channel: str = "") -> str | None:
        """None if `msg` (received as the bytes `wire`) is authentic, from an allowed sender,
        of this run and new; else the reason it is refused (also counted)."""
        reason = self._reason(msg, wire, {allowed} if isinstance(allowed, str) else allowed,
                              channel)
        if reason is not None:
            self.rejected[reason] += 1
        return reason

    def _reason(self, msg, wire: bytes | None, allowed: set[str], channel: str) -> str | None:
        auth = msg.auth
        tag = bytes(auth.tag)
        if not tag:  # a robot with no radio neighbours tags its message for nobody
            return "not addressed here" if auth.sender and not auth.receivers else "unsigned"
        if self.run_id is not None and auth.run_id != self.run_id:
            return "other run"
        if auth.sender not in allowed:
            return "sender not allowed here"
        if auth.sender not in self.keyring.identities:
            return "unknown sender"
        receivers = list(auth.receivers)
        at = -1 if wire is None else wire.rfind(tag)
        if len(tag) != TAG_BYTES * len(receivers) or at < 0 or not _is_slack(
                wire[at + len(tag):]):
            return "bad tag"  # the tags are the message's last field: only padding follows
        me = self.keyring.identity
        if me is not None and me not in receivers:
            return "not addressed here"
        body = wire[:at]
        for index, receiver in enumerate(receivers):
            if me is not None and receiver != me:
                continue
            key = self.keyring.key(auth.sender, receiver)
            expected = None if key is None else _tag(key, body)
            got = tag[index * TAG_BYTES:(index + 1) * TAG_BYTES]
            if expected is None or not hmac.compare_digest(expected, got):
                return "bad tag"
        if self.run_id is None:
            self.run_id = int(auth.run_id)
        slot = (channel, auth.sender)
        if auth.seq <= self.last_seq.get(slot, 0):
            return "replayed"
        self.last_seq[slot] = auth.seq
        return None


@dataclass
class Authenticator:
    """A node's signer and verifier, or neither when the run is insecure (`keyring` empty).

    A secure node subscribes through `subscribe`, which takes the messages raw: the verifier
    needs the bytes as sent.  While the node's callback runs, `check(msg)` finds them."""

    signer: Signer | None
    verifier: Verifier | None
    seconds: float = 0.0
    """time spent tagging and checking (the node's report shows it)"""
    operations: int = 0
    undecodable: int = 0
    """raw messages that did not deserialise as their topic's type"""
    _wire: dict = field(default_factory=dict)

    @classmethod
    def for_node(cls, keyring_folder: str, identity: str, run_id: int = 0) -> Authenticator:
        """`run_id`: the launch's (0: the keyring's own)."""
        if not keyring_folder:
            return cls(None, None)
        keyring = Keyring.load(Path(keyring_folder), identity)
        return cls(Signer(keyring, run_id), Verifier(keyring, run_id))

    @property
    def secure(self) -> bool:
        return self.signer is not None

    def sign(self, msg, receivers: list[str]):
        """What to publish: `msg` itself when insecure, else its tagged bytes."""
        if self.signer is None:
            return msg
        start = time.perf_counter()
        wire = self.signer.sign(msg, receivers)
        self.seconds += time.perf_counter() - start
        self.operations += 1
        return wire

    def subscribe(self, node, msg_class: type, topic: str, callback, qos, prefilter=None):
        """`node.create_subscription`, raw when secure or with a `prefilter` (wire bytes ->
        False to drop the message before it is deserialised): `callback` gets a message."""
        if self.verifier is None and prefilter is None:
            return node.create_subscription(msg_class, topic, callback, qos)
        from rclpy.serialization import deserialize_message

        def on_wire(wire: bytes) -> None:
            if prefilter is not None and not prefilter(wire):
                return
            try:
                msg = deserialize_message(wire, msg_class)
            except Exception:  # noqa: BLE001 - bytes that are not this type: a forgery
                self.undecodable += 1
                return
            if self.verifier is None:
                callback(msg)
                return
            self._wire[id(msg)] = wire
            try:
                callback(msg)
            finally:
                self._wire.pop(id(msg), None)

        return node.create_subscription(msg_class, topic, on_wire, qos, raw=True)

    def check(self, msg, allowed: str | set[str], channel: str = "") -> str | None:
        if self.verifier is None:
            return None
        start = time.perf_counter()
        reason = self.verifier.check(msg, self._wire.get(id(msg)), allowed, channel)
        self.seconds += time.perf_counter() - start
        self.operations += 1
        return reason

    def report(self) -> str:
        """', auth 12.3 ms over 456 messages' (empty when insecure)."""
        if self.signer is None:
            return ""
        return f", auth {1e3 * self.seconds:.1f} ms over {self.operations} messages"

    def robots(self) -> list[str]:
        """Every robot identity of the keyring (the receivers of a policy update)."""
        if self.signer is None:
            return []
        return [i for i in self.signer.keyring.identities if i.startswith("robot_")]


def allowed_senders(topic: str, msg) -> str | None:
    """Who may publish `msg` on `topic` (group prefixes /env_<k> ignored); None: a topic
    whose messages carry no Auth block."""
    parts = [p for p in topic.split("/") if p and not p.startswith("env_")]
    if not hasattr(msg, "auth") or not parts:
        return None
    if parts[0].startswith("robot_") and len(parts) == 2:
        return parts[0] if parts[1] in ("command", "transition") else "simulator"
    if parts == ["comm"]:
        return f"robot_{msg.sender_id}"
    if parts == ["policy_update"]:
        return "trainer"
    return "simulator"  # world_state, episode_result
