"""Observers, controllers, the operator's references: the delay-compensating control."""
