"""What every Face Tissue panel shares: its place, the Face Tissue tab of the 3D viewport,
and a last line saying what the next step still needs."""


class SidebarPanel:
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Face Tissue"


def next_step(layout, step: str, missing: list[str]) -> None:
    """``step`` can run when nothing is ``missing``; say so, or say what is."""
    if missing:
        layout.label(text=f"Before {step}: {', '.join(missing)}", icon='ERROR')
    else:
        layout.label(text=f"Next: {step}", icon='FORWARD')
