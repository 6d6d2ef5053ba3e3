"""The server's side of the robot link: validated plans onto robot command streams, sessions that follow
them, live control onto control streams. Only Redis and the wire contract (``shared``) are used here."""
