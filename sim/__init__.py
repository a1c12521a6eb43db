"""vldrive-sim: the client side — SDK, closed-loop simulator on highway-env, load generator.

No torch here: this package must run on a load-generating machine of its own. It uses the
generated gRPC stubs in `wire.v1` (pure protobuf) and nothing of the model or the server (the
import-linter contracts in pyproject.toml hold it to that).
"""
