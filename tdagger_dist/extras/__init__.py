"""Import glue for optional third-party libraries that have their own set-up route.

Below the layers that use them: ``extras.lerobot`` for lerobot.
"""
