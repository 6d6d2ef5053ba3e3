"""``uspilot auth``: make bearer tokens and the hashed entries configuration keeps of them."""

from __future__ import annotations

import json
import sys
from typing import Annotated, Literal

import typer

from server.security.auth import hash_token, new_token
from server.settings import TokenSpec

auth_app = typer.Typer(help="Bearer tokens for the HTTP API (roles: viewer, operator).", no_args_is_help=True)


@auth_app.command("token")
def token(name: Annotated[str, typer.Option(help="Who holds the token (shown in the audit stream).")],
          role: Annotated[Literal["viewer", "operator"], typer.Option(help="viewer: read sessions, stop; "
                                                                      "operator: also execute and control.")]
          = "viewer") -> None:
    """Print a new token (give it to the client, once) and its hashed entry for USPILOT_AUTH__TOKENS."""
    try:
        plain, spec = new_token(name, role)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"token: {plain}")
    typer.echo(f"entry: {spec.model_dump_json()}")
    typer.echo(f"USPILOT_AUTH__TOKENS='{json.dumps([spec.model_dump()])}'")


@auth_app.command("hash")
def hash_cmd(name: Annotated[str, typer.Option(help="Who holds the token.")],
             role: Annotated[Literal["viewer", "operator"], typer.Option()] = "viewer") -> None:
    """Hash an existing token read from standard input (not the command line, which shells keep)."""
    plain = sys.stdin.readline().strip()
    if not plain:
        typer.echo("error: give the token on standard input", err=True)
        raise typer.Exit(2)
    try:
        spec = TokenSpec(name=name, role=role, sha256=hash_token(plain))
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(spec.model_dump_json())
