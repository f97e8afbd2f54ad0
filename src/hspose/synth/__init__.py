"""hspose.synth"""
