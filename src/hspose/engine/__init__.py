"""hspose.engine"""
