"""maic watch: a live view of a running swarm in the browser (docs/WATCH.md)."""
