"""hspose.layers"""
