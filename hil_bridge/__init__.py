"""The application: ECU client over CAN, lap recorder, MCAP logging, replay, console and CLI.

Import-light: importing the bridge never imports torch (the vcan VM tests depend on it).
"""
