"""How maic is run: the `maic` command, figures, and (later) the swarm launcher."""
