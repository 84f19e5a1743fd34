<?xml version="1.0"?>
<!--
  emplan-mav: generic 11x7 in thin-electric propeller for the emx8 model.
  Written for this project (not copied): the coefficients are a smooth
  parametric fit  C_T(J) = 0.105 - 0.02 J - 0.15 J^2,
                  C_P(J) = 0.048 + 0.02 J - 0.07 J^2,
  chosen to match the public shape of small-UAV propeller data
  (static C_T ~ 0.10, C_T/C_P ~ 2.2, zero thrust near J ~ 0.78,
  peak efficiency ~ 0.71 near J = 0.5).  Ixx for a 25 g, 0.279 m prop:
  (1/12) m D^2.
-->
<propeller name="emx8 11x7" version="1.1">
  <ixx unit="KG*M2"> 1.6e-04 </ixx>
  <diameter unit="IN"> 11.0 </diameter>
  <numblades> 2 </numblades>
  <constspeed> 0 </constspeed>
  <table name="C_THRUST" type="internal">
    <tableData>
         0.00   0.10500
         0.05   0.10362
         0.10   0.10150
         0.15   0.09862
         0.20   0.09500
         0.25   0.09062
         0.30   0.08550
         0.35   0.07963
         0.40   0.07300
         0.45   0.06563
         0.50   0.05750
         0.55   0.04862
         0.60   0.03900
         0.65   0.02862
         0.70   0.01750
         0.75   0.00563
         0.80  -0.00700
         0.85  -0.02000
    </tableData>
  </table>
  <table name="C_POWER" type="internal">
    <tableData>
         0.00   0.04800
         0.05   0.04883
         0.10   0.04930
         0.15   0.04943
         0.20   0.04920
         0.25   0.04863
         0.30   0.04770
         0.35   0.04643
         0.40   0.04480
         0.45   0.04283
         0.50   0.04050
         0.55   0.03782
         0.60   0.03480
         0.65   0.03142
         0.70   0.02770
         0.75   0.02362
         0.80   0.01920
         0.85   0.01443
    </tableData>
  </table>
</propeller>
