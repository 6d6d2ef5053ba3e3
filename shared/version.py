"""The wire-contract version, in a module of its own so every other module can import it without cycles."""

# Bump on any incompatible change to a model in `shared`: both ends refuse entries of another version.
SCHEMA_VERSION: int = 1
