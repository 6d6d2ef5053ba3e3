"""The HTTP edge's guards: bearer tokens with roles."""
