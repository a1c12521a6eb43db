"""The wire contract, torch-free: what the server and every client share.

* `wire.v1` — the messages and the `vldrive.v1.Policy` service, generated from
  ``protos/vldrive/v1/policy.proto`` (the only description of the messages);
* `wire.errors` — the error codes and their one table onto HTTP and gRPC status;
* `wire.instructions` — the instruction language (LMDrive's instruction types and their
  paraphrases) a client may send and the model's vocabulary is trained on.

Imports nothing above it (no torch, no model, no server): `sim/` stands on this alone.
"""
