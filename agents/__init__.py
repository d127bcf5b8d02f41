"""What an agent is: its network, its world, its graph and its one batched step."""
