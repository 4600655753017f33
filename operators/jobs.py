"""Run a core step (a generator of Progress) from an operator, with progress and cancel.

In the UI the step advances on a timer, a bar in the status bar shows how far
it is and Esc cancels it between chunks. From scripts and ``blender -b`` it
runs to the end at once, printing progress in background mode. Blender data is
written only once the step has finished, so a cancel or an error leaves the
scene untouched and a finished job is one undo step.
"""

import functools

import bpy

from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.progress import Progress


def _status_bar_draw(progress: Progress, title: str):
    def draw(header, _context):
        layout = header.layout
        if "progress" in bpy.types.UILayout.bl_rna.functions:
            row = layout.row()
            row.ui_units_x = 24
            row.progress(factor=progress.fraction, type='BAR',
                         text=f"{title}: {progress.fraction:.0%} {progress.message}")
        else:
            layout.label(text=f"{title}: {progress.fraction:.0%} {progress.message}")
        layout.label(text="Esc to cancel", icon='EVENT_ESC')
    return draw


def reports_errors(execute):
    """An operator's execute that turns the core's error into a report and a cancel.

    The operators check and compute before they write Blender data, so a cancel
    leaves the scene as it was.
    """

    @functools.wraps(execute)
    def wrapper(self, context):
        try:
            return execute(self, context)
        except FaceTissueError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}

    return wrapper


class JobOperator:
    """Mixin for operators whose work is a core step.

    Subclasses define ``make_step(context)`` (returns the generator; raise
    FaceTissueError for bad input) and ``finish(context, result)`` (writes
    Blender data, returns the report text; sets ``warn`` when it is a warning), and a
    hidden ``use_modal`` property: invoked from the UI the job runs modal, from a script
    or ``blender -b`` to the end.
    """

    job_title = "Face Tissue"
    warn = False
    _timer = None
    _step = None
    _last_print = -1.0

    def make_step(self, context):
        raise NotImplementedError

    def finish(self, context, result) -> str:
        raise NotImplementedError

    # -- synchronous ---------------------------------------------------------
    def run_now(self, context):
        wm = context.window_manager
        try:
            step = self.make_step(context)
        except FaceTissueError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        wm.progress_begin(0, 100)
        try:
            while True:
                try:
                    p = next(step)
                except StopIteration as done:
                    result = done.value
                    break
                wm.progress_update(int(p.fraction * 100))
                self._print_progress(p)
        except FaceTissueError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        finally:
            wm.progress_end()
        self._report_finished(context, result)
        return {'FINISHED'}

    def _report_finished(self, context, result):
        text = self.finish(context, result)
        self.report({'WARNING'} if self.warn else {'INFO'}, text)

    def _print_progress(self, p: Progress):
        if bpy.app.background and (p.fraction - self._last_print >= 0.1 or p.fraction >= 1.0):
            self._last_print = p.fraction
            print(f"{self.job_title}: {p.fraction:4.0%} {p.message}", flush=True)

    # -- modal ----------------------------------------------------------------
    def start_modal(self, context):
        try:
            self._step = self.make_step(context)
        except FaceTissueError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.modal_handler_add(self)
        self._show(context, Progress(0.0, "starting"))
        return {'RUNNING_MODAL'}

    def _show(self, context, p: Progress):
        context.window_manager.progress_update(int(p.fraction * 100))
        if context.workspace is not None:
            context.workspace.status_text_set(_status_bar_draw(p, self.job_title))

    def _end(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        self._step = None

    def modal(self, context, event):
        try:
            return self._advance(context, event)
        except BaseException:
            # Whatever went wrong, the timer and the status bar are not left behind.
            if self._step is not None:
                self._step.close()
            self._end(context)
            raise

    def _advance(self, context, event):
        if event.type == 'ESC':
            self._step.close()
            self._end(context)
            self.report({'WARNING'}, f"{self.job_title}: cancelled, nothing was changed")
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'RUNNING_MODAL'}
        try:
            p = next(self._step)
        except StopIteration as done:
            self._end(context)
            self._report_finished(context, done.value)
            return {'FINISHED'}
        except FaceTissueError as e:
            self._end(context)
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self._show(context, p)
        return {'RUNNING_MODAL'}

    def cancel(self, context):
        # Blender ends a modal operator this way when its window closes or a file loads.
        if self._step is not None:
            self._step.close()
        self._end(context)

    @staticmethod
    def can_run_modal(context) -> bool:
        return not bpy.app.background and context.window is not None

    def invoke(self, context, _event):
        self.use_modal = True
        return self.execute(context)

    def execute(self, context):
        if self.use_modal and self.can_run_modal(context):
            return self.start_modal(context)
        return self.run_now(context)
