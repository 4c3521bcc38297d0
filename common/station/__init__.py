"""The two stations' periods: receive, play out, step and send, once for every runner."""
