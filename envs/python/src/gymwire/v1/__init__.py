"""Generated protobuf and gRPC stubs of ``proto/gymwire/v1`` (see ``gymwire._codegen``)."""
