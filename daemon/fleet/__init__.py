"""The fleet link: events over MQTT, artifacts to S3-compatible storage, through a durable outbox.

One module per job: ``settings`` (the [fleet] config section), ``topics`` (the topic tree, keys
and versioned payloads), ``outbox`` (store and forward in SQLite), ``publisher`` (MQTT),
``uploader`` (S3), ``link`` (what the daemon calls), ``commands`` (`acr fleet ...`).
docs/FLEET.md documents the wire side.
"""
