"""Ten scenes the tolerance defaults were not tuned on (a QA sweep of session 28), as tolfarm scene
documents: `SCENES[name]`. bench/untuned_calibration.py renders them to a sweep of tolerances.

tiny_light (a 0.04 x 0.04 light of radiance ~5500: ~1% of one pixel at 48^2), window_sky (a
closed room lit by a constant sky through a window, camera inside), dark_room (most pixels below
0.1), white_deep (albedo 0.95, max_depth 20), coloured (saturated light and walls), corridor (four
lamps down a 12-long corridor), many_lights (25 small lights), grazing_sun (a heightfield, sun at
4 degrees), big_emitter (a visible 2 x 2 light panel). All 48^2.
"""
import math

CAM = {"position": [0.0, 0.0, 3.9], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0],
       "vfov_deg": 39.3077, "width": 48, "height": 48}


def q(corner, eu, ev, mat):
    return {"type": "quad", "corner": corner, "edge_u": eu, "edge_v": ev, "material": mat}


def room(wall="white", left="red", right="green", floor="white", ceil="white", back=None):
    # 2x2x2 room open towards +z (gap_room's orientation: fronts face inward)
    return [q([-1, -1, -1], [0, 0, 2], [2, 0, 0], floor),
            q([-1, -1, -1], [2, 0, 0], [0, 2, 0], back or wall),
            q([-1, -1, -1], [0, 2, 0], [0, 0, 2], left),
            q([1, -1, -1], [0, 0, 2], [0, 2, 0], right),
            q([-1, 1, -1], [2, 0, 0], [0, 0, 2], ceil)]  # ceiling faces down


def boxes(mat="white"):
    return [{"type": "box", "min": [-0.55, -1.0, -0.55], "max": [-0.05, 0.1, -0.05], "rotate_y_deg": 20.0, "material": mat},
            {"type": "box", "min": [0.15, -1.0, -0.2], "max": [0.65, -0.5, 0.3], "rotate_y_deg": -15.0, "material": mat}]


def down_light(cx, cz, s, y=0.995, mat="light"):
    return q([cx - s / 2, y, cz - s / 2], [s, 0, 0], [0, 0, s], mat)


def doc(desc, materials, shapes, env=None, depth=8, cam=None):
    return {"description": desc, "camera": cam or dict(CAM), "materials": materials, "shapes": shapes,
            "environment": env or {"type": "black"}, "max_depth": depth}


M = {"white": {"albedo": [0.75, 0.75, 0.75]}, "red": {"albedo": [0.63, 0.065, 0.05]},
     "green": {"albedo": [0.14, 0.45, 0.09]}}
SCENES = {}

# 1. tiny very bright light off-centre near the back-left corner, NEE on
SCENES["tiny_light"] = doc("2x2x2 room, one 0.04 x 0.04 light of radiance 6000 near the back-left ceiling corner",
    {**M, "light": {"albedo": [0, 0, 0], "emission": [6000.0, 5600.0, 5000.0]}},
    room() + boxes() + [down_light(-0.7, -0.7, 0.04)])

# 2. closed room lit only by a constant sky through a window in the right wall; camera inside
win = (-0.3, 0.5, -0.6, 0.2)  # window z in [-0.6, 0.2], y in [-0.3, 0.5] on the x = +1 wall
z0, z1, y0, y1 = win[2], win[3], win[0], win[1]
rw = "white"
right_wall = [q([1, -1, -1], [0, 0, z0 + 1], [0, 2, 0], rw),          # z from -1 to z0
              q([1, -1, z1], [0, 0, 1 - z1 + 1.0], [0, 2, 0], rw),   # z from z1 to 2 (room is closed at z=2)
              q([1, -1, z0], [0, 0, z1 - z0], [0, y0 + 1, 0], rw),   # below window
              q([1, y1, z0], [0, 0, z1 - z0], [0, 1 - y1, 0], rw)]   # above window
closed = [q([-1, -1, -1], [0, 0, 3], [2, 0, 0], "white"),      # floor (z -1..2)
          q([-1, -1, -1], [2, 0, 0], [0, 2, 0], "white"),      # back wall
          q([-1, -1, -1], [0, 2, 0], [0, 0, 3], "red"),        # left wall
          q([-1, 1, -1], [2, 0, 0], [0, 0, 3], "white"),       # ceiling
          q([-1, -1, 2], [0, 2, 0], [2, 0, 0], "white")]       # front wall behind the camera, faces -z
SCENES["window_sky"] = doc("closed room (x,y in [-1,1], z in [-1,2]) lit only by a constant white sky through a 0.8 x 0.8 window in the right wall; camera inside",
    M, closed + right_wall + boxes(), env={"type": "constant", "radiance": [1.0, 1.0, 1.0]},
    cam={**CAM, "position": [0.0, 0.0, 1.9], "vfov_deg": 60.0})

# 3. very dark: the radiosity-box layout with a dim light, most pixels below 0.1
SCENES["dark_room"] = doc("2x2x2 room with a 0.3 x 0.3 light of radiance 1.2: most pixels below 0.1",
    {**M, "light": {"albedo": [0, 0, 0], "emission": [1.2, 1.1, 1.0]}},
    room() + boxes() + [down_light(0.0, 0.0, 0.3)])

# 4. high albedo, deep interreflection (closed box, camera inside), max_depth 20
closed_w = [dict(s, material="w95") for s in closed] + [q([1, -1, -1], [0, 0, 3], [0, 2, 0], "w95")]
SCENES["white_deep"] = doc("closed box of albedo 0.95 everywhere, 0.3 x 0.3 light, max_depth 20",
    {"w95": {"albedo": [0.95, 0.95, 0.95]}, "light": {"albedo": [0, 0, 0], "emission": [5.0, 5.0, 5.0]}},
    closed_w + boxes("w95") + [down_light(0.0, 0.3, 0.3)], depth=20,
    cam={**CAM, "position": [0.0, 0.0, 1.9], "vfov_deg": 60.0})

# 5. coloured light, strongly coloured walls
SCENES["coloured"] = doc("orange-red light, saturated blue/green/magenta walls",
    {"blue": {"albedo": [0.03, 0.05, 0.85]}, "grn": {"albedo": [0.02, 0.8, 0.05]},
     "mag": {"albedo": [0.8, 0.02, 0.6]}, "yel": {"albedo": [0.85, 0.75, 0.02]},
     "light": {"albedo": [0, 0, 0], "emission": [40.0, 8.0, 1.0]}},
    room(wall="blue", left="grn", right="mag", floor="yel", ceil="blue") + boxes("grn") + [down_light(0.0, 0.0, 0.4)])

# 6. long corridor, 1 wide 1 tall 12 long, lamps every 3 units, camera at one end
L = 12.0
cor = [q([-0.5, 0, -L], [0, 0, L], [1, 0, 0], "white"),          # floor up
       q([-0.5, 1, -L], [1, 0, 0], [0, 0, L], "white"),          # ceiling down
       q([-0.5, 0, -L], [0, 1, 0], [0, 0, L], "red"),            # left wall faces +x
       q([0.5, 0, -L], [0, 0, L], [0, 1, 0], "white"),           # right wall faces -x
       q([-0.5, 0, -L], [1, 0, 0], [0, 1, 0], "white"),          # far end faces +z
       q([-0.5, 0, 0.0], [0, 1, 0], [1, 0, 0], "white")]         # near end behind camera, faces -z
lamps = [q([-0.1, 0.995, -z - 0.1], [0.2, 0, 0], [0, 0, 0.2], "light") for z in (1.5, 4.5, 7.5, 10.5)]
SCENES["corridor"] = doc("corridor 1 x 1 x 12, four 0.2 x 0.2 ceiling lamps, camera at one end looking down it",
    {**M, "light": {"albedo": [0, 0, 0], "emission": [60.0, 55.0, 45.0]}}, cor + lamps,
    cam={**CAM, "position": [0.0, 0.5, -0.2], "look_at": [0.0, 0.45, -6.0], "vfov_deg": 50.0})

# 7. many small emitters: 5x5 grid of 0.06 lights on the ceiling with different colours
ems, mats = [], dict(M)
for i in range(5):
    for j in range(5):
        k = f"l{i}{j}"
        c = [(1 + i) * 12.0, (1 + j) * 10.0, (6 - i) * 8.0]
        mats[k] = {"albedo": [0, 0, 0], "emission": c}
        ems.append(down_light(-0.8 + 0.4 * i, -0.8 + 0.4 * j, 0.06, mat=k))
SCENES["many_lights"] = doc("room with 25 small (0.06) lights of different colours on the ceiling", mats,
                            room() + boxes() + ems)

# 8. heightfield at grazing sun (elevation ~4 degrees)
el = math.radians(4.0)
SCENES["grazing_sun"] = doc("fractal mountain under a sky, sun at 4 degrees elevation",
    {"rock": {"albedo": [0.42, 0.38, 0.33]}, "ground": {"albedo": [0.30, 0.28, 0.20]}},
    [{"type": "heightfield", "center": [0.0, 0.0, 0.0], "size": [10.0, 10.0], "height": 3.2, "resolution": 64,
      "beta": 1.8, "mountain": True, "seed": 7, "material": "rock"},
     q([-12.0, -0.002, -12.0], [0, 0, 24.0], [24.0, 0, 0], "ground")],
    env={"type": "sky", "zenith": [0.25, 0.42, 0.90], "horizon": [0.75, 0.82, 0.95], "ground": [0.2, 0.18, 0.15],
         "sun_direction": [math.cos(el) * 0.8, math.sin(el), math.cos(el) * -0.6],
         "sun_radiance": [1300.0, 1100.0, 800.0], "sun_angular_radius_deg": 1.5},
    cam={**CAM, "position": [0.0, 1.0, 13.0], "look_at": [0.0, 1.5, 0.0], "vfov_deg": 30.0})

# 9. large flat emitter visible in frame: the back wall is a light panel (radiance 3), one box
SCENES["big_emitter"] = doc("room whose back wall (2 x 2) is an emitter of radiance 3, visible, with boxes in front",
    {**M, "panel": {"albedo": [0, 0, 0], "emission": [3.0, 3.0, 3.0]}},
    room(back="panel", ceil="white") + boxes())
