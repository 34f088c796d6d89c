"""KF board digital twin and hardware bridge."""
