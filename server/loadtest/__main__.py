"""``python -m server.loadtest --endpoint route --concurrency 4 --requests 100``."""

from server.loadtest.cli import main

main()
