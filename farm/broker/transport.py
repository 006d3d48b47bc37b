"""kombu's Redis transport, made to survive a corrupt entry in a queue's list.

kombu parses every entry it pops (BRPOP, or RPOP when polling) as its JSON envelope
(headers, properties, body encoded as ``properties.body_encoding`` says) in the
worker's main process, before Celery sees a message, and nothing there catches a
failure: one entry that is not JSON, JSON that is not an envelope (a list, a string,
an object without ``properties``) or a body that its encoding cannot decode (invalid
base64) raised out of the event loop and stopped Celery's main process, the whole
``farm worker`` with it. Celery's own ``on_decode_error`` only ever sees the messages
kombu did parse (a body its serializer refuses).

Here such an entry is dropped where it is parsed: it has already left the list, it is
in no ``unacked`` hash (kombu files a message there only once parsed), so nothing of
it is left to redeliver. It is logged, and counted by reason in the ledger's
``<prefix>:broker:dropped`` hash (:func:`~farm.broker.queues.dropped_key`, the
operator's ``farm_broker_messages_dropped_total``); the consumer goes on with the next
entry. Nothing a job needs is lost: a real job's message that got mangled is
re-published by reconciliation (the ledger still has the job queued).

The app uses it through ``broker_transport``, and through the scheme of a
``redis+socket://`` URL (:func:`broker_url`; :func:`farm.broker.celery_app.make_celery`).
"""

from __future__ import annotations

import binascii
import json
import logging
from typing import Any

import redis
from kombu.transport import TRANSPORT_ALIASES
from kombu.transport import redis as kombu_redis

from farm.broker.queues import dropped_key

log = logging.getLogger("farm.broker")

#: Why an entry was dropped (the labels of the drop counter).
NOT_JSON = "not-json"
NOT_AN_ENVELOPE = "not-an-envelope"
BAD_BODY = "bad-body-encoding"
#: JSON that kombu's decoder refuses: its type tags (``{"__type__": ...}``) naming an
#: unknown type or holding a value that type cannot take, or nesting too deep.
UNDECODABLE = "undecodable"
DROP_REASONS = (NOT_JSON, NOT_AN_ENVELOPE, BAD_BODY, UNDECODABLE)

#: How much of a dropped entry the log shows.
_SHOWN = 200


#: What kombu's parse of a popped entry raises when the entry is not JSON text.
_NOT_JSON = (json.JSONDecodeError, UnicodeDecodeError)
#: What else its parse raises: its object hook's ValueError (an unknown ``__type__``),
#: TypeError or decimal's InvalidOperation (an ArithmeticError) for a tagged value of
#: the wrong kind, RecursionError for JSON nested too deep.
_UNDECODABLE = (ValueError, TypeError, ArithmeticError, RecursionError)


class PoisonedEntry(Exception):
    """A broker entry that is no message: dropped, with ``reason`` (a
    :data:`DROP_REASONS` label) and the ``detail`` the log gives."""

    def __init__(self, reason: str, detail: str, raw: object):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail, self.raw = reason, detail, raw


def _not_json(exc: BaseException) -> PoisonedEntry:
    """The entry kombu could not parse, as a poisoned one (its text or bytes kept where
    the error holds them)."""
    raw = getattr(exc, "doc", None) or getattr(exc, "object", None)
    reason = NOT_JSON if isinstance(exc, _NOT_JSON) else UNDECODABLE
    return PoisonedEntry(reason, f"{type(exc).__name__}: {exc}", raw)


def _shown(raw: object) -> str:
    text = repr(raw)
    return text if len(text) <= _SHOWN else f"{text[:_SHOWN]}... ({len(text)} characters)"


class Message(kombu_redis.Channel.Message):  # type: ignore[misc, name-defined]
    """kombu's message, whose parsing failures say that the entry is poisoned."""

    def __init__(self, payload: Any, channel: Any = None, **kwargs: Any):
        props = payload.get("properties") if isinstance(payload, dict) else None
        if not isinstance(props, dict) or "delivery_tag" not in props:
            kind = type(payload).__name__
            raise PoisonedEntry(NOT_AN_ENVELOPE, f"a JSON {kind} without properties", payload)
        if not isinstance(props.get("delivery_info", {}), dict):
            raise PoisonedEntry(NOT_AN_ENVELOPE, "delivery_info is not an object", payload)
        try:
            super().__init__(payload, channel=channel, **kwargs)
        except (binascii.Error, UnicodeError) as exc:
            raise PoisonedEntry(BAD_BODY, f"{type(exc).__name__}: {exc}", payload) from exc
        except (TypeError, KeyError, AttributeError, ValueError) as exc:
            raise PoisonedEntry(NOT_AN_ENVELOPE, f"{type(exc).__name__}: {exc}", payload) from exc


class Channel(kombu_redis.Channel):  # type: ignore[misc]
    """kombu's Redis channel, parsing each popped entry with the drop above."""

    Message = Message
    #: The ledger's key prefix (FarmSettings.key_prefix), for the drop counter.
    farm_key_prefix = "bg"
    from_transport_options = (*kombu_redis.Channel.from_transport_options, "farm_key_prefix")

    def drop(self, exc: PoisonedEntry, queue: str | None) -> None:
        """Log the entry and count it; a Redis that does not take the count is no reason
        to stop consuming."""
        log.error(
            "dropped a corrupt broker entry from queue %s (%s): %s; entry %s",
            queue or "?",
            exc.reason,
            exc.detail,
            _shown(exc.raw),
        )
        try:
            with self.conn_or_acquire() as client:
                client.hincrby(dropped_key(self.farm_key_prefix), exc.reason, 1)
        except redis.RedisError as err:
            log.warning("could not count the dropped entry: %s", err)

    def _brpop_read(self, **options: Any) -> bool:
        """kombu's, with an entry it cannot parse dropped (it has left the list; kombu
        does not say which of the queues it came from).

        kombu parses the entry and hands it to the delivery in one expression, so an
        error of the delivery's own (Celery's handling of a real message) is told from
        the parse's by the transport's count of deliveries: it is raised as it is."""
        delivered = getattr(self.connection, "deliveries", 0)
        try:
            return bool(super()._brpop_read(**options))
        except _UNDECODABLE as exc:
            if getattr(self.connection, "deliveries", 0) != delivered:
                raise  # the message was parsed: not the entry's fault
            self.drop(_not_json(exc), None)
            return True

    def _get(self, queue: str) -> Any:
        """kombu's polling get, skipping the entries it cannot parse."""
        while True:
            try:
                return super()._get(queue)
            except _UNDECODABLE as exc:
                self.drop(_not_json(exc), queue)


class Transport(kombu_redis.Transport):  # type: ignore[misc]
    """kombu's Redis transport (``redis://`` and ``rediss://`` alike) with :class:`Channel`."""

    Channel = Channel
    #: Entries parsed and handed to delivery (:meth:`Channel._brpop_read` reads it).
    deliveries = 0

    def _deliver(self, message: Any, queue: str) -> None:
        self.deliveries += 1
        try:
            super()._deliver(message, queue)
        except PoisonedEntry as exc:
            channel = next((c for c in self.channels if isinstance(c, Channel)), None)
            if channel is None:
                log.error("dropped a corrupt broker entry from queue %s: %s", queue, exc)
            else:
                channel.drop(exc, queue)


#: For ``broker_transport``.
TRANSPORT = f"{__name__}:Transport"
#: The scheme of a URL whose transport its scheme names (``<scheme>+socket://``: kombu
#: takes the transport from before the ``+``, over ``broker_transport``).
ALIAS = "farm-redis"
TRANSPORT_ALIASES.setdefault(ALIAS, TRANSPORT)


def broker_url(url: str) -> str:
    """``url`` naming this transport where the URL itself names one (``redis+socket``);
    ``redis://`` and ``rediss://`` keep theirs (``broker_transport`` picks it)."""
    scheme, sep, rest = url.partition("+")
    if sep and scheme == "redis" and "://" in rest:
        return f"{ALIAS}+{rest}"
    return url
