"""The wire-contract version, in a module of its own so every other module can import it without cycles."""

# Bump on any incompatible change to a model in `shared`: both ends refuse entries of another version.
#: 2: reports are drafts until an operator signs them (ReportEnvelope status, patient, signer, events).
SCHEMA_VERSION: int = 2


def check_schema_version(version: int) -> int:
    """Refuse payloads of another contract version rather than half-understand them (a field validator)."""
    if version != SCHEMA_VERSION:
        raise ValueError(f"schema_version {version} is not supported (this side speaks {SCHEMA_VERSION})")
    return version
