"""Registers every command group's module on the app (import order sets the help order)."""
