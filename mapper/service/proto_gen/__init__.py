"""Generated gRPC stubs (grpcio-tools); do not edit."""
