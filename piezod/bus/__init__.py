"""The Zenoh API: keys, message codecs, the daemon's server side, and the client (client.py)."""
