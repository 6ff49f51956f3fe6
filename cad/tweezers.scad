// gripforce: the rigid "tweezers" that carry two FSR 402 sensors.
//
// The subject pinches the block between thumb and index finger; each finger
// presses one FSR 402 lying in a shallow pocket on an outer face. A round yellow
// marker sits in a recess on the camera side, centred between the two sensors,
// and a 5 mm sync LED sits in a seat next to it, so the camera sees both.
// The rear end bolts to the stand (stand.scad) with two M3 screws.
//
// Coordinates = print orientation (mm): the part lies on the bed at z = 0.
//   x: along the body, rear end (mount) at x = 0, tip at x = body_length
//   y: across; thumb-side face at y = -grip_width/2, index-side face at +grip_width/2
//   z: up; the top face (z = body_height) is the camera side
// Every sloped surface is at most 45 degrees from vertical, so nothing but the bed
// face needs support. Render: `make -C cad` (see docs/cad.md).
//
// Presets: tweezers.json (OpenSCAD Customizer; `openscad -p tweezers.json -P wide ...`).
// When included from another file, set `gripforce_library = true;` first so that
// the part is not instantiated.

/* [Body] */
// Length of the body from the rear end (mount) to the tip
body_length = 75; // [50:0.5:150]
// Distance between the two outer (sensor) faces: the pinch span without sensors
grip_width = 20; // [12:0.5:40]
// Height along the camera axis; the sensor pockets must fit on the side faces
body_height = 24; // [20:0.5:40]
// Radius of the vertical body corners (plan view)
corner_r = 3; // [0:0.5:10]
// Wall of each arm beside the window
arm_t = 4; // [2:0.1:10]
// Window between the arms: start and end along x (window_end <= window_start: no window)
window_start = 20; // [0:0.5:100]
window_end = 38; // [0:0.5:100]
// Corner radius of the window
window_r = 2; // [0:0.5:5]
// Thinnest wall any feature may leave (checked by the asserts and by the tests)
min_wall = 1.6; // [0.8:0.1:4]

/* [FSR 402 pockets] */
// Diameter of the FSR 402 pad (datasheet: about 18.3 mm)
fsr_pad_d = 18.3; // [10:0.05:30]
// Thickness of the sensor (datasheet: about 0.45 mm); the pocket stays shallower
fsr_thickness = 0.45; // [0.2:0.01:1.5]
// Diametral clearance around the pad
pad_clearance = 0.4; // [0:0.05:2]
// Pocket depth: just under the sensor thickness so that the finger presses the sensor
pocket_depth = 0.4; // [0.1:0.01:1.4]
// Horizontal width of the sloped pocket rim (>= pocket_depth keeps the rim <= 45 deg)
pocket_chamfer = 0.8; // [0:0.05:3]
// Pocket centre along x (the pocket is centred in z on the side face)
pad_x = 55; // [20:0.5:140]
// Width of the channel for the sensor's tail (tail width plus clearance; measure yours)
tail_w = 8; // [3:0.1:15]

/* [Yellow marker] */
// Diameter of the round yellow marker (sticker or printed disc)
marker_d = 10; // [3:0.5:20]
// Depth of its recess in the camera-side face
marker_depth = 1; // [0.2:0.1:5]

/* [Sync LED] */
// Centre of the LED seat along x (camera-side face, y = 0)
led_x = 68; // [10:0.5:150]
// Flange diameter of a 5 mm LED (the flange rests on the bottom of the seat)
led_flange_d = 5.8; // [5:0.05:7]
// Diametral clearance of the seat
led_clearance = 0.3; // [0:0.05:1]
// Depth of the seat; the rest of the 8.6 mm LED body stands out towards the camera
led_seat_depth = 4; // [1:0.1:10]
// Through hole under the seat for the two leads (2.54 mm pitch)
led_lead_hole_d = 3.6; // [3:0.1:5]

/* [Mount to the stand] */
// M3 clearance hole diameter
mount_hole_d = 3.4; // [2:0.1:6]
// Position of the first mount hole along x, and spacing of the second
mount_hole_x = 5; // [3:0.5:50]
mount_hole_spacing = 10; // [5:0.5:50]
// Hex nut trap on the camera side: width across flats (M3: 5.5 + clearance) and depth
nut_af = 5.8; // [0:0.1:12]
nut_depth = 2.5; // [0:0.1:8]

/* [Rendering] */
// Facets of a full circle
facets = 64; // [16:8:256]

/* [Hidden] */
eps = 0.01;
pocket_d = fsr_pad_d + pad_clearance;          // pocket floor diameter
pocket_rim_d = pocket_d + 2 * pocket_chamfer;  // pocket diameter at the face
pocket_z = body_height / 2;                    // pocket centre height
led_bore_d = led_flange_d + led_clearance;
mount_hole_x2 = mount_hole_x + mount_hole_spacing;
nut_cc = nut_af / cos(30);                     // nut trap across corners
has_window = window_end > window_start;

// ---- parameter checks (each names the parameter, the rule and the value) ----
assert(body_length > 0 && grip_width > 0 && body_height > 0,
       str("body_length, grip_width, body_height must be > 0, got ",
           [body_length, grip_width, body_height]));
assert(pocket_depth > 0 && pocket_depth < fsr_thickness,
       str("pocket_depth must be > 0 and < fsr_thickness (", fsr_thickness,
           ") so the sensor stands proud, got ", pocket_depth));
assert(pocket_chamfer >= pocket_depth,
       str("pocket_chamfer must be >= pocket_depth (", pocket_depth,
           ") to keep the rim overhang <= 45 deg, got ", pocket_chamfer));
assert(pad_clearance >= 0, str("pad_clearance must be >= 0, got ", pad_clearance));
assert(pocket_rim_d + 2 * min_wall <= body_height,
       str("body_height must be >= pocket rim diameter + 2*min_wall = ",
           pocket_rim_d + 2 * min_wall, ", got ", body_height));
assert(pad_x - pocket_rim_d / 2 >= min_wall && pad_x + pocket_rim_d / 2 + min_wall <= body_length,
       str("pad_x must keep the pocket (rim diameter ", pocket_rim_d,
           ") inside the body with min_wall, got pad_x=", pad_x, " body_length=", body_length));
assert(tail_w + 2 * pocket_chamfer < pocket_d,
       str("tail_w must be < pocket diameter - 2*pocket_chamfer, got ", tail_w));
assert(corner_r >= 0 && 2 * corner_r < min(body_length, grip_width),
       str("corner_r must be >= 0 and < half the body width, got ", corner_r));
assert(min_wall > 0, str("min_wall must be > 0, got ", min_wall));
assert(marker_d > 0 && marker_d + 2 * min_wall <= grip_width,
       str("marker_d must be > 0 and <= grip_width - 2*min_wall = ",
           grip_width - 2 * min_wall, ", got ", marker_d));
assert(marker_depth > 0 && marker_depth + min_wall <= body_height,
       str("marker_depth must be > 0 and leave min_wall, got ", marker_depth));
assert(led_bore_d + 2 * min_wall <= grip_width,
       str("LED seat (", led_bore_d, " mm) + 2*min_wall must fit in grip_width ", grip_width));
assert(led_lead_hole_d < led_bore_d,
       str("led_lead_hole_d must be < the seat diameter ", led_bore_d, " (the flange rests on it), got ",
           led_lead_hole_d));
assert(led_seat_depth > 0 && led_seat_depth + min_wall <= body_height,
       str("led_seat_depth must be > 0 and leave min_wall below, got ", led_seat_depth));
assert(led_x + led_bore_d / 2 + min_wall <= body_length,
       str("led_x must keep the LED seat inside the tip with min_wall, got ", led_x));
assert(abs(led_x - pad_x) >= (led_bore_d + marker_d) / 2 + min_wall,
       str("LED seat and marker recess overlap: |led_x - pad_x| must be >= ",
           (led_bore_d + marker_d) / 2 + min_wall, ", got ", abs(led_x - pad_x)));
assert(!has_window || window_end + min_wall <= pad_x - marker_d / 2,
       str("window_end must stop min_wall before the marker recess (x <= ",
           pad_x - marker_d / 2 - min_wall, "), got ", window_end));
assert(!has_window || (arm_t >= pocket_depth + min_wall && grip_width - 2 * arm_t >= 2 * window_r + 1),
       str("arm_t must be >= pocket_depth + min_wall and leave a window, got ", arm_t));
assert(!has_window || window_start >= mount_hole_x2 + max(mount_hole_d, nut_cc) / 2 + min_wall,
       str("window_start must leave the mount holes in solid material (>= ",
           mount_hole_x2 + max(mount_hole_d, nut_cc) / 2 + min_wall, "), got ", window_start));
assert(!has_window || led_x > window_end + led_bore_d / 2 + min_wall,
       str("led_x must lie beyond the window (> ", window_end + led_bore_d / 2 + min_wall, "), got ", led_x));
assert(mount_hole_x - max(mount_hole_d, nut_cc) / 2 >= min_wall,
       str("mount_hole_x must leave min_wall to the rear end, got ", mount_hole_x));
assert(max(mount_hole_d, nut_cc) + 2 * min_wall <= grip_width,
       str("mount holes / nut traps must fit in grip_width, got ", grip_width));
assert(mount_hole_spacing >= max(mount_hole_d, nut_cc) + min_wall,
       str("mount_hole_spacing must be >= nut/hole size + min_wall, got ", mount_hole_spacing));
assert(nut_af == 0 || nut_af > mount_hole_d, str("nut_af must be 0 or > mount_hole_d, got ", nut_af));
assert(nut_depth >= 0 && nut_depth + min_wall <= body_height,
       str("nut_depth must be >= 0 and leave min_wall, got ", nut_depth));
assert(facets >= 16 && facets % 8 == 0, str("facets must be a multiple of 8 and >= 16, got ", facets));

// ---- geometry ----
module rounded_rect(size, r) {
  if (r <= 0) square(size);
  else translate([r, r]) offset(r = r, $fn = facets) square([size[0] - 2 * r, size[1] - 2 * r]);
}

// Pocket for one FSR pad, opening towards +y at y = 0 (floor at y = -pocket_depth):
// a flat floor of diameter pocket_d and a rim sloping out by pocket_chamfer; then
// the tail channel (same depth, sloped edges) running from the pocket to x = 0.
module pocket_cutter() {
  // pad: frustum from the floor (pocket_d) to the face (pocket_rim_d), extended outside
  translate([pad_x, 0, pocket_z]) rotate([-90, 0, 0]) {
    translate([0, 0, -pocket_depth])
      cylinder(h = pocket_depth, d1 = pocket_d, d2 = pocket_rim_d, $fn = facets);
    cylinder(h = 1, d1 = pocket_rim_d, d2 = pocket_rim_d + 2 * pocket_chamfer / pocket_depth, $fn = facets);
  }
  // tail channel: trapezoid in (y, z), extruded along x from past x = 0 to the pocket centre
  k = pocket_chamfer / pocket_depth;  // run along z per unit depth of the sloped edges
  translate([-1, 0, pocket_z]) rotate([90, 0, 90])  // polygon x -> y, polygon y -> z
    linear_extrude(height = pad_x + 1)
      polygon([[-pocket_depth, -tail_w / 2], [-pocket_depth, tail_w / 2],
               [1, tail_w / 2 + k * (pocket_depth + 1)], [1, -tail_w / 2 - k * (pocket_depth + 1)]]);
}

module hex_prism(af, h) {
  rotate([0, 0, 30]) cylinder(h = h, d = af / cos(30), $fn = 6);
}

module tweezers() {
  difference() {
    linear_extrude(height = body_height)
      difference() {
        translate([0, -grip_width / 2]) rounded_rect([body_length, grip_width], corner_r);
        if (has_window)
          translate([window_start, -grip_width / 2 + arm_t])
            rounded_rect([window_end - window_start, grip_width - 2 * arm_t], window_r);
      }
    // FSR pockets on both outer faces (index side +y, thumb side -y)
    translate([0, grip_width / 2, 0]) pocket_cutter();
    mirror([0, 1, 0]) translate([0, grip_width / 2, 0]) pocket_cutter();
    // yellow marker recess, centred between the sensors on the camera side
    translate([pad_x, 0, body_height - marker_depth])
      cylinder(h = marker_depth + 1, d = marker_d, $fn = facets);
    // LED seat (flange rests on its floor) and the lead hole through to the bottom
    translate([led_x, 0, body_height - led_seat_depth])
      cylinder(h = led_seat_depth + 1, d = led_bore_d, $fn = facets);
    translate([led_x, 0, -1])
      cylinder(h = body_height + 2, d = led_lead_hole_d, $fn = facets);
    // mount: two vertical M3 holes with nut traps on the camera side
    for (x = [mount_hole_x, mount_hole_x2]) {
      translate([x, 0, -1]) cylinder(h = body_height + 2, d = mount_hole_d, $fn = facets);
      if (nut_af > 0 && nut_depth > 0)
        translate([x, 0, body_height - nut_depth]) hex_prism(nut_af, nut_depth + 1);
    }
  }
}

// Colour parts for previews: sensors, marker and LED (not part of the print)
module tweezers_hardware() {
  for (s = [1, -1])
    color("dimgray") translate([pad_x, s * (grip_width / 2 - pocket_depth), pocket_z])
      rotate([-s * 90, 0, 0]) cylinder(h = fsr_thickness, d = fsr_pad_d, $fn = facets);
  color("gold") translate([pad_x, 0, body_height - marker_depth])
    cylinder(h = marker_depth, d = marker_d - 0.2, $fn = facets);
  color("lime") translate([led_x, 0, body_height - led_seat_depth]) {
    cylinder(h = 1, d = led_flange_d, $fn = facets);
    cylinder(h = 8.6 - 2.5, d = 5, $fn = facets);
    translate([0, 0, 8.6 - 2.5]) sphere(d = 5, $fn = facets);
  }
}

// Set to true for a preview with the sensors, marker and LED in place
show_hardware = false;

if (is_undef(gripforce_library)) {
  color("lightsteelblue") tweezers();
  if (show_hardware) tweezers_hardware();
}
