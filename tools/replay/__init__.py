"""``teleop-replay``: one module per subcommand (info, report, play, resim, recover)."""
