"""The CT import as an artist meets it, in a real Blender window (under Xvfb).

    HOME=$(mktemp -d) blender --factory-startup --enable-event-simulate \
        --python tests/gui_session.py -- ZIP OUT_DIR

Installs ZIP, then drives the UI from a timer: starts the modal import from the
panel's operator, presses Esc (a simulated key event) and checks that nothing
changed; imports again to the end, checks the status-bar progress was shown,
undoes once and checks the import is gone. Screenshots go to OUT_DIR. Exits 0
when every check passed, 1 otherwise, printing GUI-CHECK lines.
"""

import os
import sys
import tempfile
import traceback

import bpy

zip_path, out_dir = sys.argv[sys.argv.index("--") + 1:][:2]
os.makedirs(out_dir, exist_ok=True)
failures = []
state = {"phase": "splash", "ticks": 0, "status_seen": False}


def check(ok, what):
    print(f"GUI-CHECK {'ok  ' if ok else 'FAIL'} {what}", flush=True)
    if not ok:
        failures.append(what)


def view3d():
    win = bpy.context.window_manager.windows[0]
    for area in win.screen.areas:
        if area.type == 'VIEW_3D':
            region = next(r for r in area.regions if r.type == 'WINDOW')
            return win, area, region
    raise RuntimeError("no 3D viewport in the startup file")


def scroll_sidebar(steps):
    """Mouse wheel over the Face Tissue tab: down for steps > 0."""
    win, area, _region = view3d()
    sidebar = next(r for r in area.regions if r.type == 'UI')
    x, y = sidebar.x + sidebar.width // 2, sidebar.y + sidebar.height // 2
    win.event_simulate(type='MOUSEMOVE', value='NOTHING', x=x, y=y)
    kind = 'WHEELDOWNMOUSE' if steps > 0 else 'WHEELUPMOUSE'
    for _ in range(abs(steps)):
        win.event_simulate(type=kind, value='PRESS', x=x, y=y)
        win.event_simulate(type=kind, value='RELEASE', x=x, y=y)


def snapshot():
    s = bpy.context.scene
    return (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.collections),
            s.facetissue.ct_bone is None, s.facetissue.ct_skin is None)


def screenshot(name):
    """The X screen as the artist sees it (Blender's own screenshot reads black under Xvfb)."""
    import shutil
    import subprocess

    path = os.path.join(out_dir, name)
    if shutil.which("import"):
        subprocess.run(["import", "-window", "root", path], check=True, timeout=30)
    else:
        win, area, region = view3d()
        with bpy.context.temp_override(window=win, area=area, region=region):
            bpy.ops.screen.screenshot(filepath=path)


def start_import():
    win, area, region = view3d()
    settings = bpy.context.scene.facetissue
    with bpy.context.temp_override(window=win, area=area, region=region):
        return bpy.ops.facetissue.import_ct('INVOKE_DEFAULT', filepath=settings.ct_path,
                                            target_faces=20000)


def finish(code):
    print(f"GUI-CHECK done: {len(failures)} failure(s)", flush=True)
    os._exit(code)


def tick():
    try:
        return step()
    except Exception:  # a broken check must end the session, not hang it
        traceback.print_exc()
        failures.append("exception")
        finish(1)


def step():
    phase = state["phase"]
    state["ticks"] += 1
    if phase == "splash":
        # a fresh profile opens with the splash screen: a click beside it closes it
        win = bpy.context.window_manager.windows[0]
        win.event_simulate(type='MOUSEMOVE', value='NOTHING', x=40, y=win.height // 2)
        win.event_simulate(type='LEFTMOUSE', value='PRESS', x=40, y=win.height // 2)
        win.event_simulate(type='LEFTMOUSE', value='RELEASE', x=40, y=win.height // 2)
        state["phase"] = "setup"
        return 0.5
    if phase == "setup":
        from bl_ext.user_default.facetissue.facetissue_addon import progress
        from bl_ext.user_default.facetissue.facetissue_addon.ct import phantom

        folder = tempfile.mkdtemp(prefix="ft-gui-ct-")
        vol = progress.run(phantom.HeadPhantom(spacing=(1.5, 1.2, 1.2)).volume())
        progress.run(phantom.write_dicom_series(vol, folder))
        bpy.context.scene.facetissue.ct_path = folder
        win, area, region = view3d()
        area.spaces.active.show_region_ui = True
        sidebar = next(r for r in area.regions if r.type == 'UI')
        if "active_panel_category" in sidebar.bl_rna.properties:
            try:
                sidebar.active_panel_category = "Face Tissue"
            except (TypeError, AttributeError):  # read-only in some versions
                pass
        state["before"] = snapshot()
        check(start_import() == {'RUNNING_MODAL'}, "the panel's import runs as a modal job")
        state["phase"], state["ticks"] = "cancel", 0
        return 0.05
    if phase == "cancel":
        if state["ticks"] == 2:
            win = bpy.context.window_manager.windows[0]
            win.event_simulate(type='ESC', value='PRESS')
            win.event_simulate(type='ESC', value='RELEASE')
            return 0.2
        if state["ticks"] < 6:
            return 0.1
        check(snapshot() == state["before"], "Esc cancels and leaves the scene untouched")
        bpy.ops.ed.undo_push(message="before import")
        state["before"] = snapshot()
        check(start_import() == {'RUNNING_MODAL'}, "import started again")
        state["phase"], state["ticks"] = "run", 0
        return 0.05
    if phase == "run":
        if bpy.context.scene.facetissue.ct_skin is None:
            if state["ticks"] == 3:
                from bl_ui.space_statusbar import STATUSBAR_HT_header

                state["status_seen"] = (STATUSBAR_HT_header.draw.__name__ == "draw"
                                        and STATUSBAR_HT_header.draw.__qualname__.startswith(
                                            "_status_bar_draw"))
                screenshot("gui_import_progress.png")
            if state["ticks"] > 600:
                check(False, "import finished within 60 s")
                finish(1)
            return 0.1
        check(state["status_seen"], "progress was drawn in the status bar")
        s = bpy.context.scene.facetissue
        check(len(s.ct_skin.data.polygons) > 10000, "skin mesh made")
        check(snapshot()[0] == state["before"][0] + 2, "two objects added")
        state["phase"], state["ticks"] = "undo", 0
        return 0.5
    if phase == "undo":
        if state["ticks"] == 1:
            # open the sidebar's Face Tissue tab for the screenshot: click its label
            win, area, region = view3d()
            sidebar = next(r for r in area.regions if r.type == 'UI')
            x, y = sidebar.x + sidebar.width - 8, sidebar.y + sidebar.height - 170
            for kind, value in (('MOUSEMOVE', 'NOTHING'), ('LEFTMOUSE', 'PRESS'),
                                ('LEFTMOUSE', 'RELEASE')):
                win.event_simulate(type=kind, value=value, x=x, y=y)
            return 0.5
        if state["ticks"] == 2:
            screenshot("gui_ct_panel.png")
            win, area, region = view3d()
            with bpy.context.temp_override(window=win, area=area, region=region):
                bpy.ops.ed.undo()
            return 0.5
        check(snapshot() == state["before"], "one undo removes the whole import")
        state["phase"], state["ticks"] = "paint", 0
        return 0.2
    if phase == "paint":
        return paint_step()
    if phase == "tissue":
        return tissue_step()
    if phase == "undo-steps":
        return undo_steps()
    if phase == "face":
        return face_step()
    if phase == "picker":
        return picker_step()
    return None


def paint_step():
    """Step 2 as an artist does it: a brush stroke on the skull paints the bad mask."""
    import numpy as np

    win, area, region = view3d()
    s = bpy.context.scene.facetissue
    if state["ticks"] == 1:
        with bpy.context.temp_override(window=win, area=area, region=region):
            bpy.ops.facetissue.import_ct(filepath=s.ct_path, target_faces=20000)
            bpy.ops.facetissue.height_map(resolution_theta=256, resolution_height=256)
            bpy.ops.facetissue.new_masks()
            skull = s.ct_bone
            for obj in bpy.context.view_layer.objects:
                obj.hide_set(obj != skull)  # the default cube would hide the skull
                obj.select_set(obj == skull)
            bpy.context.view_layer.objects.active = skull
            bpy.ops.view3d.view_axis(type='FRONT')
            bpy.ops.view3d.view_selected()
            state["areas"] = len(win.screen.areas)
            # One click: Image Editors with the mask and the map, Texture Paint, black brush.
            check(bpy.ops.facetissue.paint_masks() == {'FINISHED'}, "Paint Masks runs")
        check(skull.mode == 'TEXTURE_PAINT', "the skull is in Texture Paint")
        editors = [a for a in win.screen.areas if a.type == 'IMAGE_EDITOR']
        shown = {a.spaces.active.image for a in editors}
        print(f"GUI-NOTE areas {state['areas']} -> {len(win.screen.areas)}, image editors "
              f"show {[i.name if i else None for i in shown]}")
        check(len(editors) >= 2 and {s.bad_mask, s.height_map} <= shown,
              "the mask and the height map open in Image Editors")
        paint = bpy.context.scene.tool_settings.image_paint
        brush = paint.brush
        check(brush is not None and tuple(brush.color) == (0.0, 0.0, 0.0),
              "a black brush is active")
        if brush is not None:
            brush.size = 40
        state["white"] = int((np.array(s.bad_mask.pixels[:])[0::4] < 0.5).sum())
        return 0.5
    if state["ticks"] == 2:
        cx, cy = region.x + region.width // 2, region.y + region.height // 2
        win.event_simulate(type='MOUSEMOVE', value='NOTHING', x=cx - 60, y=cy)
        win.event_simulate(type='LEFTMOUSE', value='PRESS', x=cx - 60, y=cy)
        for k in range(1, 13):
            win.event_simulate(type='MOUSEMOVE', value='NOTHING', x=cx - 60 + 10 * k, y=cy)
        win.event_simulate(type='LEFTMOUSE', value='RELEASE', x=cx + 60, y=cy)
        return 0.5
    if state["ticks"] == 3:
        screenshot("gui_paint.png")
        slot = bpy.context.scene.tool_settings.image_paint
        mat = s.ct_bone.active_material
        check(mat is not None and mat.node_tree.nodes.active.image == s.bad_mask,
              "the skull's paint slot is the bad mask")
        check(slot.mode == 'MATERIAL', "texture paint paints the material's slot")
        black = int((np.array(s.bad_mask.pixels[:])[0::4] < 0.5).sum())
        print(f"GUI-NOTE a simulated stroke changed {black - state['white']} mask cells")
        check(black > state["white"] + 50, "a brush stroke on the skull paints the bad mask")
        with bpy.context.temp_override(window=win, area=area, region=region):
            check(bpy.ops.facetissue.paint_masks() == {'FINISHED'}, "a second click goes back")
        check(s.ct_bone.mode == 'OBJECT' and len(win.screen.areas) == state["areas"]
              and not s.painting, "back: Object Mode, the Image Editors closed")
        s.face = s.ct_bone  # any other mesh: the pairs only have to be drawn
        for i in (0, 100, 200):
            bpy.ops.facetissue.landmark_add(source_index=i, target_index=i)
        scroll_sidebar(10)  # down to the Registration panel
        return 0.5
    if state["ticks"] == 4:
        from bl_ext.user_default.facetissue.panels import registration_panel

        check(registration_panel.drawn["pairs"] > 0, "the landmark pairs are drawn in the viewport")
        screenshot("gui_pairs.png")
        state["phase"], state["ticks"] = "tissue", 0
    return 0.2


def tissue_step():
    """Step 4: the tissue built from the panel's settings, shown in Solid mode, one prism
    broken by hand in Edit Mode and found again by Check Prisms."""
    import numpy as np

    win, area, region = view3d()
    s = bpy.context.scene.facetissue
    md = sys.modules["bl_ext.user_default.facetissue.scene.meshes"]
    if state["ticks"] == 1:
        s.landmarks.clear()
        with bpy.context.temp_override(window=win, area=area, region=region):
            bpy.ops.facetissue.build_exo_surface(fill='BIHARMONIC')
        skin = s.ct_skin
        sv, sf = md.mesh_vertices(skin.data).astype(np.float64), md.mesh_triangles(skin.data)
        front = sf[(sv[sf][:, :, 1] < np.percentile(sv[:, 1], 15)).all(axis=1)]
        used = np.unique(front)
        remap = np.full(len(sv), -1)
        remap[used] = np.arange(len(used))
        face = bpy.data.objects.new("Face", md.mesh_from_arrays("Face", sv[used], remap[front]))
        bpy.context.scene.collection.objects.link(face)
        s.face = face
        for i in (0, len(used) // 2, len(used) - 1):  # the face is the skin's own front
            bpy.ops.facetissue.landmark_add(source_index=i, target_index=int(used[i]))
        with bpy.context.temp_override(window=win, area=area, region=region):
            check(bpy.ops.facetissue.align_landmarks(mode='SIMILARITY') == {'FINISHED'},
                  "Align from Pairs runs")
        s.max_thickness = 0.02
        with bpy.context.temp_override(window=win, area=area, region=region):
            check(bpy.ops.facetissue.build_tissue(max_thickness=s.max_thickness,
                                                  fill=s.tissue_fill) == {'FINISHED'},
                  "the tissue builds from the panel's settings")
        for obj in bpy.context.view_layer.objects:
            obj.hide_set(obj not in (s.tissue, s.exo_surface))
        space = area.spaces[0]
        check(space.shading.color_type == 'VERTEX', "Solid mode shows the thickness colours")
        with bpy.context.temp_override(window=win, area=area, region=region):
            bpy.ops.view3d.view_axis(type='FRONT')
            bpy.ops.view3d.view_all()
        return 0.5
    if state["ticks"] in (2, 3, 4):  # scroll the sidebar down to the Tissue panel
        sidebar = next(r for r in area.regions if r.type == 'UI')
        x, y = sidebar.x + sidebar.width // 2, sidebar.y + sidebar.height // 2
        win.event_simulate(type='MOUSEMOVE', value='NOTHING', x=x, y=y)
        for _ in range(8):
            win.event_simulate(type='WHEELDOWNMOUSE', value='PRESS', x=x, y=y)
            win.event_simulate(type='WHEELDOWNMOUSE', value='RELEASE', x=x, y=y)
        return 0.3
    if state["ticks"] == 5:
        screenshot("gui_tissue_panel.png")
        tissue = s.tissue
        me = tissue.data
        n = len(me.vertices) // 2
        inverted = np.zeros(len(me.polygons), bool)
        me.attributes["prism_inverted"].data.foreach_get("value", inverted)
        state["inverted"] = int(inverted.sum())
        # The artist pushes one inner vertex far sideways in Edit Mode: its prisms invert.
        for obj in bpy.context.view_layer.objects:
            obj.select_set(obj == tissue)
        bpy.context.view_layer.objects.active = tissue
        with bpy.context.temp_override(window=win, area=area, region=region):
            bpy.ops.object.mode_set(mode='EDIT')
            bpy.ops.mesh.select_all(action='DESELECT')
        import bmesh

        bm = bmesh.from_edit_mesh(me)
        bm.verts.ensure_lookup_table()
        target = n + n // 2
        bm.verts[target].co.x += 0.03
        bmesh.update_edit_mesh(me)
        with bpy.context.temp_override(window=win, area=area, region=region):
            check(bpy.ops.facetissue.check_prisms() == {'FINISHED'},
                  "Check Prisms runs in Edit Mode")
        check(tissue.mode == 'EDIT', "the tissue stays in Edit Mode")
        bm = bmesh.from_edit_mesh(me)
        bm.verts.ensure_lookup_table()
        check(bm.verts[target].select, "the broken prism's vertices are selected")
        return 0.5
    if state["ticks"] == 6:
        screenshot("gui_tissue_check.png")
        with bpy.context.temp_override(window=win, area=area, region=region):
            bpy.ops.object.mode_set(mode='OBJECT')
        me = s.tissue.data
        me_inv = np.zeros(len(me.polygons), bool)
        me.attributes["prism_inverted"].data.foreach_get("value", me_inv)
        print(f"GUI-NOTE inverted prisms {state['inverted']} after the build, "
              f"{int(me_inv.sum())} after the hand edit")
        check(me_inv.sum() > state["inverted"], "the hand-broken prisms are found")
        state["report"] = s.tissue_report
        with bpy.context.temp_override(window=win, area=area, region=region):
            # as the panel's button starts it: a modal job with progress and Esc
            check(bpy.ops.facetissue.fix_inverted('INVOKE_DEFAULT', method='LOCAL')
                  == {'RUNNING_MODAL'}, "Fix Inverted (local) runs modal")
        return 1.0
    if state["ticks"] == 7:
        if s.tissue_report == state["report"] and state.setdefault("fix_waits", 0) < 20:
            if not state["fix_waits"]:
                screenshot("gui_fix_progress.png")  # the status bar's bar, while it runs
            state["fix_waits"] += 1
            state["ticks"] -= 1  # not done yet: this tick again
            return 0.5
        me = s.tissue.data
        me_inv = np.zeros(len(me.polygons), bool)
        me.attributes["prism_inverted"].data.foreach_get("value", me_inv)
        check("-> 0 inverted prisms" in s.tissue_report and not me_inv.any(),
              "the modal Fix Inverted ends with no inverted prism")
        print(f"GUI-NOTE {s.tissue_report}")
        path = os.path.join(tempfile.mkdtemp(), "tissue.feb")
        with bpy.context.temp_override(window=win, area=area, region=region):
            check(bpy.ops.facetissue.export_tissue(filepath=path, allow_inverted=True)
                  == {'FINISHED'} and os.path.getsize(path) > 1000, "Export writes a .feb")
        scroll_sidebar(20)  # down to the Export panel
        return 0.5
    if state["ticks"] == 8:
        screenshot("gui_export_panel.png")
        state["phase"], state["ticks"] = "undo-steps", 0
    return 0.2


def _nudge_face():
    bpy.context.scene.facetissue.face.location.x += 0.01  # something for the fit to undo
    bpy.context.view_layer.update()  # matrix_world follows the location


UNDO_STEPS = [
    # (what, set-up, operator call, what to look at). The operator's second argument asks
    # for an undo step, as a click in the UI makes one; plain script calls make none.
    ("Build Exo-surface", None,
     lambda: bpy.ops.facetissue.build_exo_surface('EXEC_DEFAULT', True, fill='BADNESS'),
     lambda s: s.exo_surface.get("ft_fill")),
    ("Build Tissue", None,
     lambda: bpy.ops.facetissue.build_tissue('EXEC_DEFAULT', True, max_thickness=0.016),
     lambda s: round(max(a.value for a in s.tissue.data.attributes["thickness"].data), 6)),
    ("Align from Pairs", _nudge_face,
     lambda: bpy.ops.facetissue.align_landmarks('EXEC_DEFAULT', True, mode='RIGID'),
     lambda s: tuple(round(v, 9) for row in s.face.matrix_world for v in row)),
]


def undo_steps():
    """Each step's operator, then one undo: the scene is as before the step."""
    win, area, region = view3d()
    s = bpy.context.scene.facetissue
    k, phase = divmod(state["ticks"] - 1, 3)
    if k >= len(UNDO_STEPS):
        state["phase"], state["ticks"] = "face", 0
        return 0.2
    what, prepare, run, look = UNDO_STEPS[k]
    with bpy.context.temp_override(window=win, area=area, region=region):
        if phase == 0:
            if prepare is not None:
                prepare()
            state["before"] = look(s)
            # Script calls made since the last undo step are not in the undo history;
            # an artist's clicks are. Mark where the scene is now, as a click would.
            bpy.ops.ed.undo_push(message=f"before {what}")
            check(run() == {'FINISHED'}, f"{what} runs")
            state["after"] = look(bpy.context.scene.facetissue)
        elif phase == 1:
            bpy.ops.ed.undo()
        else:
            now = look(bpy.context.scene.facetissue)
            if not (state["after"] != state["before"] and now == state["before"]):
                print(f"GUI-NOTE {what}: before {str(state['before'])[:80]}, after "
                      f"{str(state['after'])[:80]}, after undo {str(now)[:80]}")
            check(state["after"] != state["before"] and now == state["before"],
                  f"one undo takes {what} back")
    return 0.5


MEDIAPIPE = os.path.abspath(os.path.join("..", "shared", "data", "face-mediapipe-canonical",
                                         "canonical_face_model.obj"))


def face_step():
    """Issues 11 and 14 as an artist meets them: MediaPipe's face imported, placed and
    adapted onto the CT skin (one undo takes the adaptation back), its tissue and the
    thickness report, the muscle template, a smile baked, the live preview following an
    activation, and a modal bake cancelled by Esc with nothing changed."""
    import numpy as np

    win, area, region = view3d()
    s = bpy.context.scene.facetissue
    tick_ = state["ticks"]
    ctx = {"window": win, "area": area, "region": region}
    if tick_ == 1:
        if not os.path.exists(MEDIAPIPE):
            print(f"GUI-NOTE no {MEDIAPIPE}: the face and animation checks are skipped")
            state["phase"], state["ticks"] = "picker", 0
            return 0.2
        for obj in bpy.context.view_layer.objects:
            obj.hide_set(False)
        with bpy.context.temp_override(**ctx):
            check(bpy.ops.facetissue.import_scan(filepath=MEDIAPIPE, role='FACE') == {'FINISHED'},
                  "Import Scan reads MediaPipe's face as the face")
        check(s.face.data.uv_layers.keys() == ["UVMap"], "the face keeps its UV map")
        pipeline = sys.modules["bl_ext.user_default.facetissue.operators.pipeline"]
        pipeline.centre_on(s.face, s.ct_skin)
        s.landmarks.clear()
        with bpy.context.temp_override(**ctx):
            check(bpy.ops.facetissue.refine_icp() == {'FINISHED'}, "the face is placed by ICP")
            state["placed"] = np.array(s.face.matrix_world)
            bpy.ops.ed.undo_push(message="before Adapt Face")
            check(bpy.ops.facetissue.adapt_face('EXEC_DEFAULT', True, target='CT_SKIN')
                  == {'FINISHED'}, "Adapt Face runs")
        keys = s.face.data.shape_keys
        check(keys is not None and "FT Generic" in keys.key_blocks,
              "the shape before adaptation is the key FT Generic")
        return 0.5
    if tick_ == 2:
        with bpy.context.temp_override(**ctx):
            bpy.ops.ed.undo()
        s = bpy.context.scene.facetissue
        check(s.face.data.shape_keys is None, "one undo takes the adaptation back")
        with bpy.context.temp_override(**ctx):
            bpy.ops.facetissue.adapt_face(target='CT_SKIN')
            check(bpy.ops.facetissue.build_tissue() == {'FINISHED'}, "the tissue builds")
            check(bpy.ops.facetissue.fix_inverted(method='LOCAL') == {'FINISHED'},
                  "the inverted prisms are fixed")
            check(bpy.ops.facetissue.thickness_report() == {'FINISHED'}
                  and len(s.thickness_rows) == 16, "the thickness report lists 16 landmarks")
        print(f"GUI-NOTE {s.adapt_report}; {s.tissue_report}; {s.thickness_report}")
        for obj in bpy.context.view_layer.objects:
            obj.hide_set(obj not in (s.face, s.ct_bone))
        with bpy.context.temp_override(**ctx):
            bpy.ops.view3d.view_axis(type='FRONT')
            bpy.ops.view3d.view_all()
        return 0.5
    # Ticks between a scroll and its screenshot (the screen still shows one scroll late).
    if tick_ in (4, 5, 7, 8, 10, 11):
        scroll_sidebar(0)
        return 0.5
    if tick_ == 3:
        scroll_sidebar(-40)
        scroll_sidebar(10)
        return 0.5
    if tick_ == 6:
        screenshot("gui_face_adapted.png")  # the X screen is a scroll behind: panels 1-3
        scroll_sidebar(14)
        return 0.5
    if tick_ == 9:
        screenshot("gui_subject_face.png")
        with bpy.context.temp_override(**ctx):
            check(bpy.ops.facetissue.add_muscle_template() == {'FINISHED'}
                  and len(bpy.data.collections["FT Muscles"].objects) == 17,
                  "the muscle template places 17 muscles")
            check(bpy.ops.facetissue.bake_expression(preset='smile') == {'FINISHED'},
                  "a smile bakes to a shape key")
            check(bpy.ops.facetissue.live_preview() == {'FINISHED'} and s.live_preview,
                  "the live preview starts")
        bpy.data.objects["zygomaticus_major.L"].facetissue_muscle.activation = 0.8
        keys = s.face.data.shape_keys.key_blocks
        check("FT Live" in keys, "the live preview shows the activation on the face")
        for obj in bpy.context.view_layer.objects:
            obj.hide_set(obj is not s.face and obj.name not in
                         bpy.data.collections["FT Muscles"].objects)
        scroll_sidebar(40)
        return 0.5
    if tick_ == 10:
        return 0.5
    if tick_ == 12:
        screenshot("gui_animate_panel.png")
        with bpy.context.temp_override(**ctx):
            bpy.ops.facetissue.live_preview()
        zyg = bpy.data.objects["zygomaticus_major.R"]
        for frame, value in ((1, 0.0), (30, 1.0)):
            zyg.facetissue_muscle.activation = value
            zyg.keyframe_insert("facetissue_muscle.activation", frame=frame)
        state["before"] = snapshot() + (len(s.face.modifiers),)
        with bpy.context.temp_override(**ctx):
            result = bpy.ops.facetissue.simulate('INVOKE_DEFAULT')
        check(result == {'RUNNING_MODAL'}, "Simulate runs modal")
        return 1.0
    if tick_ == 13:
        check("FT Expressions" not in s.face.modifiers, "nothing is written while it runs")
        win.event_simulate(type='ESC', value='PRESS')
        win.event_simulate(type='ESC', value='RELEASE')
        return 1.0
    if tick_ == 14:
        check(snapshot() + (len(s.face.modifiers),) == state["before"],
              "Esc cancels the bake, nothing changed")
        state["phase"], state["ticks"] = "picker", 0
    return 0.2


def picker_step():
    """Issue 13 as an artist meets it: a folder with two CT series, the file browser's side
    panel lists them, the panel picks the cone-beam one, AUTO finds its levels and the
    histogram's lines follow the Bone slider."""
    import numpy as np
    import pydicom
    from bl_ext.user_default.facetissue.facetissue_addon import progress
    from bl_ext.user_default.facetissue.facetissue_addon.ct import phantom, volume
    from bl_ext.user_default.facetissue.operators import ct_series
    from bl_ext.user_default.facetissue.scene import images

    win, area, region = view3d()
    s = bpy.context.scene.facetissue
    tick_ = state["ticks"]
    if tick_ == 1:
        folder = tempfile.mkdtemp(prefix="ft-gui-series-")
        head = progress.run(phantom.HeadPhantom(spacing=(2.0, 1.5, 1.5)).volume())
        progress.run(phantom.write_dicom_series(head, os.path.join(folder, "head"),
                                                series_description="head"))
        small = progress.run(phantom.HeadPhantom(spacing=(3.0, 2.0, 2.0)).volume())
        cbct = volume.Volume(np.rint(small.hu * 0.6 + 750).astype(np.int16),
                             small.index_to_world, "x")
        paths = progress.run(phantom.write_dicom_series(cbct, os.path.join(folder, "dental"),
                                                        series_description="dental"))
        for p in paths:
            ds = pydicom.dcmread(p)
            ds.Manufacturer = "Planmeca"
            ds.save_as(p)
        state["series_folder"] = folder
        state["dental"] = str(pydicom.dcmread(paths[0]).SeriesInstanceUID)
        s.ct_path = folder
        s.ct_thresholds = 'AUTO'
        with bpy.context.temp_override(window=win, area=area, region=region):
            check(bpy.ops.facetissue.import_ct('INVOKE_DEFAULT') == {'RUNNING_MODAL'},
                  "File > Import > CT Volume opens the file browser")
        return 1.0
    if tick_ == 2:
        browsers = [a for w in bpy.context.window_manager.windows for a in w.screen.areas
                    if a.type == 'FILE_BROWSER']
        check(len(browsers) == 1, "one file browser")
        if browsers:
            browsers[0].spaces.active.params.directory = state["series_folder"].encode()
        return 1.5
    if tick_ == 3:
        screenshot("gui_ct_series_picker.png")
        infos = [i for i in ct_series.series_at(state["series_folder"]) if i.is_ct]
        check([i.description for i in infos] == ["head", "dental"],
              "the picker lists both series, the largest first")
        for w in bpy.context.window_manager.windows:
            for a in w.screen.areas:
                if a.type == 'FILE_BROWSER':
                    w.event_simulate(type='ESC', value='PRESS')
                    w.event_simulate(type='ESC', value='RELEASE')
        return 1.0
    if tick_ == 4:
        s.ct_series = state["dental"]
        with bpy.context.temp_override(window=win, area=area, region=region):
            check(bpy.ops.facetissue.import_ct(filepath=s.ct_path, series_uid=s.ct_series,
                                               thresholds=s.ct_thresholds,
                                               target_faces=20000) == {'FINISHED'},
                  "the panel imports the series picked")
        coll = s.ct_skin.users_collection[0]
        check(coll.name.startswith("CT dental") and bool(coll.get("ft_auto")),
              "the cone-beam series imported with AUTO levels")
        image = images.histogram_image()
        state["pixels"] = np.array(image.pixels[:]) if image is not None else None
        check(image is not None, "the histogram picture is made")
        scroll_sidebar(-30)
        return 1.0
    if tick_ == 5:
        s.bone_threshold = 700.0
        image = images.histogram_image()
        check(state["pixels"] is not None
              and not np.array_equal(np.array(image.pixels[:]), state["pixels"]),
              "the histogram's bone line follows the slider")
        return 1.0
    if tick_ == 6:
        screenshot("gui_ct_histogram.png")
        finish(1 if failures else 0)
    return None


bpy.ops.extensions.package_install_files(filepath=os.path.abspath(zip_path), repo="user_default",
                                         enable_on_install=True)
check("bl_ext.user_default.facetissue" in bpy.context.preferences.addons, "installed and enabled")
bpy.app.timers.register(tick, first_interval=1.0)
