"""The VLDrive policy server: one engine, a session store, REST and gRPC transports."""
