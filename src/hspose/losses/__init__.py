"""hspose.losses"""
