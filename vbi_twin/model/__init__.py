"""The numerical model: FE bridge, modes, PIM, vehicles, roughness, coupling and responses (no ROS)."""
