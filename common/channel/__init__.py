"""The network channel: delay, loss, duplication and ordering models, and their specs."""
