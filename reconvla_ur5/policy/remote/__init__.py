"""A policy across the network: the websocket server beside the model, the client beside the arm."""
