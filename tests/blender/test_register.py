"""register / unregister / register leaves nothing stale."""
import sys

import addon_utils
import bpy

from angie_bpy import PKG, addon_module, ensure_enabled, reset_blender

CLASS_NAMES = ("ANGIE_OT_generate", "ANGIE_OT_remove_generated", "ANGIE_OT_toggle_overlay",
               "ANGIE_OT_open_output_folder", "ANGIE_OT_install_dependencies",
               "ANGIE_OT_check_dependencies", "SEQUENCER_PT_angie", "SEQUENCER_PT_angie_model",
               "SEQUENCER_PT_angie_output", "SEQUENCER_PT_angie_overlay", "ANGIE_PG_settings",
               "ANGIE_OT_render_motion", "ANGIE_OT_reset_motion", "SEQUENCER_PT_angie_motion",
               "ANGIE_PG_train", "ANGIE_OT_train_speaker", "ANGIE_OT_pause_training",
               "ANGIE_OT_discard_training", "ANGIE_OT_use_model", "ANGIE_MT_models",
               "SEQUENCER_PT_angie_train",
               "ANGIE_OT_freeze_region", "ANGIE_OT_make_takes", "ANGIE_OT_choose_take",
               "SEQUENCER_PT_angie_regions", "ANGIE_UL_regions", "ANGIE_PG_region", "ANGIE_PG_strip")


def _registered_classes():
    """Names of every registered class defined in the add-on's package."""
    names = []
    for base in (bpy.types.Operator, bpy.types.Panel, bpy.types.PropertyGroup,
                 bpy.types.AddonPreferences, bpy.types.Menu, bpy.types.UIList):
        for c in base.__subclasses__():
            if c.__module__.startswith(PKG) and c.is_registered:
                names.append(c.__name__)
    return sorted(names)


def _our_handlers():
    found = []
    for name in dir(bpy.app.handlers):
        lst = getattr(bpy.app.handlers, name)
        if isinstance(lst, list):
            found += [(name, f) for f in lst if getattr(f, "__module__", "").startswith(PKG)]
    return found


def _op_registered(idname):
    mod, name = idname.split(".")
    try:
        getattr(getattr(bpy.ops, mod), name).get_rna_type()
        return True
    except KeyError:
        return False


def test_register_unregister_register_is_clean(capfd):
    reset_blender()
    overlay = addon_module("addon.overlay")
    cli = addon_module("operators.cli")
    assert _registered_classes() == sorted(CLASS_NAMES + ("ANGIE_AP_preferences",))
    assert hasattr(bpy.types.Scene, "angie")
    assert _op_registered("angie.generate")
    assert len(_our_handlers()) == 1
    assert overlay._handle is not None and cli._handle is not None
    first_draw, first_cli = overlay._handle, cli._handle
    prefs_cls = type(bpy.context.preferences.addons[PKG].preferences)

    addon_utils.disable(PKG, default_set=True)
    try:
        assert _registered_classes() == []
        assert not hasattr(bpy.types.Scene, "angie")
        strip_cls = getattr(bpy.types, "Strip", None) or bpy.types.Sequence
        assert not hasattr(strip_cls, "angie")          # the per-strip Regions list
        assert not _op_registered("angie.generate")
        assert _our_handlers() == []
        assert overlay._handle is None and cli._handle is None
        assert not getattr(prefs_cls, "is_registered", False)
        # the old handles are really gone: removing them again is refused
        try:
            bpy.types.SpaceSequenceEditor.draw_handler_remove(first_draw, "PREVIEW")
            raise AssertionError("draw handler still registered")
        except ValueError:
            pass
        try:
            bpy.utils.unregister_cli_command(first_cli)
            raise AssertionError("CLI command still registered")
        except ValueError:
            pass
        assert not bpy.app.timers.is_registered(addon_module("addon.env")._poll_redraw)
    finally:
        capfd.readouterr()
        addon_utils.enable(PKG, default_set=True)
    ensure_enabled()
    out = capfd.readouterr()
    assert "duplicate command" not in out.out + out.err
    overlay = sys.modules[PKG + ".addon.overlay"]
    assert _registered_classes() == sorted(CLASS_NAMES + ("ANGIE_AP_preferences",))
    assert hasattr(bpy.types.Scene, "angie")
    assert len(_our_handlers()) == 1
    assert overlay._handle is not None
    # and once more: still exactly one of everything
    addon_utils.disable(PKG, default_set=True)
    addon_utils.enable(PKG, default_set=True)
    out = capfd.readouterr()
    assert "duplicate command" not in out.out + out.err
    assert len(_our_handlers()) == 1
    assert _registered_classes() == sorted(CLASS_NAMES + ("ANGIE_AP_preferences",))
    reset_blender()


def test_scene_settings_survive_data_reset():
    reset_blender()
    s = bpy.context.scene.angie
    assert s.output_dir == "//angie/" and s.output_format == "PNG" and s.sampling == "TOP1"
