"""gonio on Bluesky (issue 15); see gonio.bluesky.plans and gonio.bluesky.callback."""
