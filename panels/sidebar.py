"""What every Face Tissue panel shares: its place, the Face Tissue tab of the 3D viewport."""


class SidebarPanel:
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Face Tissue"
