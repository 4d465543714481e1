"""Ground link over MQTT v5 (aiomqtt): status, events and signed commands. It never delays flight.

Topics, for ``v = MqttConfig.vehicle_id``:

- ``companion/<v>/status`` — retained JSON, the newest status handed to `publish_status`, sent at most
  ``status_rate_hz`` (newer status replaces an unsent one). Every status carries ``"online": true``.
  The MQTT last will is a retained ``{"vehicle": v, "online": false}`` on this same topic, so one
  retained topic tells the ground both what the companion last said and whether it is still there;
  a clean shutdown (cancelling `run`) publishes the same offline status before disconnecting.
- ``companion/<v>/event`` — JSON, QoS 1, one per `publish_event` (state transitions, latched
  faults). Events wait in a bounded queue (``queue_size``); when it is full the oldest is dropped.
- ``companion/<v>/cmd`` — JSON commands from the ground: ``{"cmd": "start"}``,
  ``{"cmd": "abort", "reason": "..."}``, ``{"cmd": "clear-teach", "confirm": true}``, each with an
  optional request ``"id"``, and signed: ``"ts"`` (Unix seconds), ``"nonce"`` and ``"sig"``, the
  HMAC-SHA256 of the canonical payload (`canonical_payload`) under the key in
  ``command_key_file``. A command that is oversized, not UTF-8 JSON, not exactly one of these shapes,
  retained, badly signed, outside the replay window (``command_max_age_s``) or a reuse of a nonce is
  refused, counted (`LinkStats.rejected`) and logged (rate-limited per reason: the first at once, then
  a count at most every 10 s). Seen nonces survive a restart (``nonce_file``).

The broker connection must be authenticated (user name and password, or a TLS client certificate)
unless ``allow_anonymous`` says otherwise; the broker is told not to send packets above
``max_command_bytes`` plus the topic and headers (MQTT v5 Maximum Packet Size), so an oversized
command is never buffered. An accepted ``abort`` is never dropped and comes out of `commands()`
before any queued command, which it supersedes.

`publish_status` and `publish_event` are plain, non-blocking calls for the event-loop thread: they
serialise and enqueue, nothing else, and never raise. `run()` is the only task: it connects,
reconnects with jittered exponential backoff (``reconnect_min_s`` doubling up to ``reconnect_max_s``)
and drains the queue; broker trouble is logged, never raised. Validated commands come out of
`commands()`. ``python -m companion.io.mqtt sign --key FILE '{"cmd": "abort"}'`` signs a command.

The modules, one job each: `commands` (bytes to a verified command, signing, the key file), `nonces`
(seen nonces, saved across restarts), `broker` (topics, authentication, TLS, backoff), `link` (the
`GroundLink` task and its queues); the command types themselves are companion.ground_commands.
"""

from __future__ import annotations

from companion.errors import CommandRejected, GroundLinkError
from companion.ground_commands import AbortCommand, ClearTeachCommand, GroundCommand, StartCommand
from companion.io.mqtt.broker import PACKET_OVERHEAD_BYTES, Topics, backoff_delays
from companion.io.mqtt.commands import (
    KEY_MAX_BYTES,
    KEY_MIN_BYTES,
    canonical_payload,
    command_signature,
    load_command_key,
    parse_command,
    sign_command,
)
from companion.io.mqtt.link import (
    COMMAND_QUEUE_SIZE,
    OFFLINE_PUBLISH_TIMEOUT_S,
    RECENT_COMMAND_IDS,
    REJECT_LOG_INTERVAL_S,
    GroundLink,
    LinkStats,
    RateLimitedLog,
    to_json_value,
)
from companion.io.mqtt.nonces import MAX_SEEN_NONCES, NONCE_FILE_VERSION, NonceStore

__all__ = [
    "COMMAND_QUEUE_SIZE", "KEY_MAX_BYTES", "KEY_MIN_BYTES", "MAX_SEEN_NONCES", "NONCE_FILE_VERSION",
    "OFFLINE_PUBLISH_TIMEOUT_S", "PACKET_OVERHEAD_BYTES", "RECENT_COMMAND_IDS", "REJECT_LOG_INTERVAL_S",
    "AbortCommand", "ClearTeachCommand", "CommandRejected", "GroundCommand", "GroundLink", "GroundLinkError",
    "LinkStats", "NonceStore", "RateLimitedLog", "StartCommand", "Topics", "backoff_delays", "canonical_payload",
    "command_signature", "load_command_key", "parse_command", "sign_command", "to_json_value",
]
