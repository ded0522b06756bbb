"""`python -m stream.viewer [--demo frames|episode|none] [--port P] [--stream-port S]`: the
operator's browser viewer (`stream.viewer._demo.main`)."""

from stream.viewer._demo import main

raise SystemExit(main())
