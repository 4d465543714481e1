"""Tests that fly the application against ArduPilot SITL."""
