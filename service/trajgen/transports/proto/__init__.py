"""Generated gRPC code of protos/trajgen/v1/trajgen.proto (regenerate: python -m
trajgen.transports.proto.generate; tests check the committed files are current)."""
