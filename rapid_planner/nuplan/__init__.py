"""nuplan"""
