"""Message authentication: per-run Ed25519 identities, signed messages, replay protection.

Why: anyone who can join the ROS domain could steer a robot, fake a result or push a policy,
and SROS2 / DDS Security is not available (the PyPI Fast DDS is built without it).  So every
message our nodes publish carries an `Auth` block: the sender's identity, the run id, a
per-sender sequence number and an Ed25519 signature over the message's canonical bytes
(`canonical_bytes`: every field in declaration order; not the CDR, whose alignment padding
is not zeroed by the serialiser and so differs between processes).  Receivers check the
run, that this sender may publish on this topic, the signature, and that the sequence number
grows.

Keyring (`hrmr launch` makes one per run, or the user provides one for remote robots): a
folder with `public.json` (run id and every node's public key, readable) and one
`<identity>.key` per node (its private key, mode 0600).  A node is handed the folder and
reads only its own private key.

Why signatures rather than HMAC with shared keys: with HMAC every receiver holds the keys it
verifies with, so one robot's key would let an insider forge the simulator; with
signatures a stolen robot key forges that robot only.  Cost: see docs/architecture.md
(threat model), measured by `hrmr bench auth`.
"""

from __future__ import annotations

import json
import os
import secrets
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

PUBLIC_FILE = "public.json"


_SCALAR_FORMATS = {
    "boolean": "?", "octet": "B", "char": "b", "uint8": "B", "int8": "b", "uint16": "<H",
    "int16": "<h", "uint32": "<I", "int32": "<i", "uint64": "<Q", "int64": "<q",
    "float": "<f", "double": "<d",
}


def canonical_bytes(msg, skip_tag: bool = True) -> bytes:
    """The message's fields in declaration order, each length-prefixed where it varies; the
    top-level `auth.tag` left out (it is what gets signed)."""
    import struct

    out = bytearray()
    _append_fields(msg, out, struct, skip_tag)
    return bytes(out)


def _append_fields(msg, out: bytearray, struct, skip_tag: bool) -> None:
    for name, field_type in msg.get_fields_and_field_types().items():
        value = getattr(msg, name)
        if skip_tag and name == "tag" and type(msg).__name__ == "Auth":
            continue
        base = field_type.split("<")[-1].rstrip(">").split("[")[0]
        is_sequence = field_type.startswith("sequence<") or field_type.endswith("]")
        if "/" in base:  # a nested message (only the top-level auth's tag is skipped)
            _append_fields(value, out, struct, skip_tag and name == "auth")
        elif base in ("string", "wstring"):
            data = str(value).encode()
            out += struct.pack("<I", len(data)) + data
        elif is_sequence:
            data = bytes(value) if isinstance(value, bytes | bytearray) else (
                value.tobytes() if hasattr(value, "tobytes") else b"".join(
                    struct.pack(_SCALAR_FORMATS[base], v) for v in value))
            out += struct.pack("<I", len(data)) + data
        else:
            out += struct.pack(_SCALAR_FORMATS[base], value)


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


def create_keyring(folder: Path, identities: list[str]) -> Path:
    """A new keyring for one run: a fresh run id and one key pair per identity."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import (
        Encoding,
        NoEncryption,
        PrivateFormat,
        PublicFormat,
    )

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    public = {}
    for identity in identities:
        key = Ed25519PrivateKey.generate()
        raw = key.private_bytes(Encoding.Raw, PrivateFormat.Raw, NoEncryption())
        _write_private(folder / f"{identity}.key", raw.hex().encode())
        public[identity] = key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw).hex()
    run_id = secrets.randbits(63)
    tmp = folder / (PUBLIC_FILE + ".tmp")
    tmp.write_text(json.dumps({"run_id": run_id, "public_keys": public}, indent=1))
    os.replace(tmp, folder / PUBLIC_FILE)
    return folder


@dataclass
class Keyring:
    """The run id and every node's public key; a node's own private key when it signs."""

    run_id: int
    public_keys: dict
    identity: str | None = None
    private_key: object = None

    @classmethod
    def load(cls, folder: Path, identity: str | None = None) -> Keyring:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import (
            Ed25519PrivateKey,
            Ed25519PublicKey,
        )

        folder = Path(folder)
        try:
            data = json.loads((folder / PUBLIC_FILE).read_text())
            run_id = int(data["run_id"])
            public = {str(k): Ed25519PublicKey.from_public_bytes(bytes.fromhex(v))
                      for k, v in data["public_keys"].items()}
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise KeyringError(f"keyring {folder}: cannot read {PUBLIC_FILE} ({err})") from None
        private = None
        if identity is not None:
            path = folder / f"{identity}.key"
            try:
                if path.stat().st_mode & 0o077:
                    raise KeyringError(f"keyring {path}: readable by others (chmod 600 it)")
                private = Ed25519PrivateKey.from_private_bytes(
                    bytes.fromhex(path.read_text().strip()))
            except OSError as err:
                raise KeyringError(f"keyring {path}: cannot read it ({err.strerror})") from None
            except ValueError as err:
                raise KeyringError(f"keyring {path}: not a private key ({err})") from None
            if identity not in public:
                raise KeyringError(f"keyring {folder}: no public key for {identity}")
        return cls(run_id, public, identity, private)


class Signer:
    """Fills a message's `auth` block and signs it: one per publishing node."""

    def __init__(self, keyring: Keyring):
        if keyring.private_key is None:
            raise KeyringError("a signer needs its node's private key")
        self.keyring = keyring
        self.seq = 0

    def sign(self, msg):
        self.seq += 1
        auth = msg.auth
        auth.sender, auth.run_id, auth.seq = self.keyring.identity, self.keyring.run_id, self.seq
        auth.tag = self.keyring.private_key.sign(canonical_bytes(msg))
        return msg


@dataclass
class Verifier:
    """Checks received messages; `reject` counts what it refused, by reason."""

    keyring: Keyring
    last_seq: dict = field(default_factory=dict)
    rejected: Counter = field(default_factory=Counter)

    def check(self, msg, allowed: str | set[str], channel: str = "") -> str | None:
        """None if `msg` is authentic, from an allowed sender, of this run and new; else the
        reason it is refused (also counted)."""
        reason = self._reason(msg, {allowed} if isinstance(allowed, str) else allowed, channel)
        if reason is not None:
            self.rejected[reason] += 1
        return reason

    def _reason(self, msg, allowed: set[str], channel: str) -> str | None:
        from cryptography.exceptions import InvalidSignature

        auth = msg.auth
        tag = bytes(auth.tag)
        if not tag:
            return "unsigned"
        if auth.run_id != self.keyring.run_id:
            return "other run"
        if auth.sender not in allowed:
            return "sender not allowed here"
        key = self.keyring.public_keys.get(auth.sender)
        if key is None:
            return "unknown sender"
        try:
            key.verify(tag, canonical_bytes(msg))
        except InvalidSignature:
            return "bad signature"
        slot = (channel, auth.sender)
        if auth.seq <= self.last_seq.get(slot, 0):
            return "replayed"
        self.last_seq[slot] = auth.seq
        return None


@dataclass
class Authenticator:
    """A node's signer and verifier, or neither when the run is insecure (`keyring` empty)."""

    signer: Signer | None
    verifier: Verifier | None

    @classmethod
    def for_node(cls, keyring_folder: str, identity: str) -> Authenticator:
        if not keyring_folder:
            return cls(None, None)
        keyring = Keyring.load(Path(keyring_folder), identity)
        return cls(Signer(keyring), Verifier(keyring))

    @property
    def secure(self) -> bool:
        return self.signer is not None

    def sign(self, msg):
        return msg if self.signer is None else self.signer.sign(msg)

    def check(self, msg, allowed: str | set[str], channel: str = "") -> str | None:
        return None if self.verifier is None else self.verifier.check(msg, allowed, channel)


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
