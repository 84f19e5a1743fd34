<?xml version="1.0"?>
<!--
  emx8: a 3.36 kg electric flying wing of the Skywalker X8 class, written for emplan-mav.

  Sources (public figures only; no other project's aircraft file was used):
  - Geometry, mass and aerodynamic derivatives: K. Gryte, R. Hann, M. Alam, J. Rohac,
    T. A. Johansen, T. I. Fossen, "Aerodynamic modeling of the Skywalker X8 fixed-wing
    unmanned aerial vehicle", ICUAS 2018 (the published parameter set, with the authors'
    notes: C_l0 = C_n0 = C_Y0 = 0 by symmetry; C_m0 = 0.0227, C_m_alpha = -0.4629,
    C_m_de = -0.2292 from flight experience; C_n_r scaled for the winglets).
  - Inertia: NTNU flight-test estimates for the X8 (Ixx 0.340, Iyy 0.165, Izz 0.400,
    Ixz -0.031 kg m^2), since the ICUAS paper gives inertia only as rough figures.
  - Stall: lift and drag beyond the linear range blended with a flat plate by a sigmoid
    (Beard and McLain, Small Unmanned Aircraft, 2012, eq. 4.9), stall at 0.27 rad.
    Tables below were generated from those formulas:
      C_L = (1-s)(C_L0 + C_La a) + s 2 sgn(a) sin^2(a) cos(a)
      C_D = (1-s)(C_D0 + C_Da1 a + C_Da2 a^2) + s max(flat plate, polar)
  - The elevator drag term C_D_de is applied to de^2 (symmetric), an assumption.
  Controls: fcs/elevator-pos-rad is the virtual elevator (symmetric elevon),
  fcs/left-aileron-pos-rad the virtual aileron (antisymmetric elevon); both are written
  by the bridge's inner loop (emplan_sim.autopilot).  Positive elevator = trailing edge
  down (nose down), positive aileron = right roll, as in Gryte et al.
-->
<fdm_config name="emx8" version="2.0" release="BETA">
  <fileheader>
    <author>emplan-mav developers</author>
    <description>Skywalker X8-class flying wing, electric, pusher</description>
  </fileheader>

  <metrics>
    <wingarea unit="M2"> 0.75 </wingarea>
    <wingspan unit="M"> 2.10 </wingspan>
    <chord unit="M"> 0.3571 </chord>
    <htailarea unit="M2"> 0.0 </htailarea>
    <htailarm unit="M"> 0.0 </htailarm>
    <vtailarea unit="M2"> 0.0 </vtailarea>
    <vtailarm unit="M"> 0.0 </vtailarm>
    <location name="AERORP" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
    <location name="EYEPOINT" unit="M"> <x> -0.2 </x> <y> 0.0 </y> <z> 0.05 </z> </location>
    <location name="VRP" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
  </metrics>

  <mass_balance>
    <ixx unit="KG*M2"> 0.340 </ixx>
    <iyy unit="KG*M2"> 0.165 </iyy>
    <izz unit="KG*M2"> 0.400 </izz>
    <ixz unit="KG*M2"> -0.031 </ixz>
    <emptywt unit="KG"> 3.364 </emptywt>
    <location name="CG" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
  </mass_balance>

  <ground_reactions>
    <contact type="STRUCTURE" name="BELLY">
      <location unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> -0.08 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 3000 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 300 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="LEFT_TIP">
      <location unit="M"> <x> 0.25 </x> <y> -1.05 </y> <z> 0.0 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 3000 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 300 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="RIGHT_TIP">
      <location unit="M"> <x> 0.25 </x> <y> 1.05 </y> <z> 0.0 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 3000 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 300 </damping_coeff>
    </contact>
  </ground_reactions>

  <propulsion>
    <engine file="emx8_motor">
      <thruster file="emx8_prop_11x7">
        <sense> 1 </sense>
        <location unit="M"> <x> 0.45 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
        <orient unit="DEG"> <roll> 0 </roll> <pitch> 0 </pitch> <yaw> 0 </yaw> </orient>
      </thruster>
    </engine>
  </propulsion>

  <aerodynamics>
    <axis name="DRAG">
      <function name="aero/force/drag_alpha">
        <description>Drag polar vs alpha (Gryte et al. 2018, with stall blending)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <table>
            <independentVar lookup="row">aero/alpha-rad</independentVar>
            <tableData>
           -0.600    0.4023
           -0.550    0.3475
           -0.500    0.2955
           -0.450    0.2467
           -0.400    0.2014
           -0.350    0.1592
           -0.300    0.1167
           -0.250    0.0743
           -0.200    0.0473
           -0.150    0.0317
           -0.100    0.0224
           -0.050    0.0184
            0.000    0.0197
            0.050    0.0263
            0.100    0.0382
            0.150    0.0553
            0.175    0.0659
            0.200    0.0777
            0.225    0.0909
            0.250    0.1054
            0.275    0.1213
            0.300    0.1384
            0.325    0.1569
            0.350    0.1767
            0.375    0.1978
            0.400    0.2202
            0.450    0.2690
            0.500    0.3231
            0.550    0.3825
            0.600    0.4471
            0.650    0.5171
            0.700    0.5923
            0.750    0.6727
            0.800    0.7585
            </tableData>
          </table>
        </product>
      </function>
      <function name="aero/force/drag_beta">
        <description>Drag due to sideslip: C_D_b1 b + C_D_b2 b^2</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <sum>
            <product> <value> -0.005843 </value> <property>aero/beta-rad</property> </product>
            <product> <value> 0.1478 </value> <property>aero/beta-rad</property> <property>aero/beta-rad</property> </product>
          </sum>
        </product>
      </function>
      <function name="aero/force/drag_elevator">
        <description>Drag due to elevator, C_D_de de^2</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <value> 0.06335 </value>
          <property>fcs/elevator-pos-rad</property>
          <property>fcs/elevator-pos-rad</property>
        </product>
      </function>
    </axis>

    <axis name="SIDE">
      <function name="aero/force/side">
        <description>Side force: C_Y_b b + (b/2V)(C_Y_p p + C_Y_r r) + C_Y_da da</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <sum>
            <product> <value> -0.2239 </value> <property>aero/beta-rad</property> </product>
            <product> <value> -0.1374 </value> <property>aero/bi2vel</property> <property>velocities/p-aero-rad_sec</property> </product>
            <product> <value> 0.0839 </value> <property>aero/bi2vel</property> <property>velocities/r-aero-rad_sec</property> </product>
            <product> <value> 0.0433 </value> <property>fcs/left-aileron-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>

    <axis name="LIFT">
      <function name="aero/force/lift_alpha">
        <description>Lift vs alpha (C_L0 = 0.0867, C_La = 4.02 /rad, stall blended)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <table>
            <independentVar lookup="row">aero/alpha-rad</independentVar>
            <tableData>
           -0.600   -0.5263
           -0.550   -0.4658
           -0.500   -0.4036
           -0.450   -0.3418
           -0.400   -0.2862
           -0.350   -0.2640
           -0.300   -0.3873
           -0.250   -0.6704
           -0.200   -0.6806
           -0.150   -0.5124
           -0.100   -0.3150
           -0.050   -0.1143
            0.000    0.0867
            0.050    0.2877
            0.100    0.4882
            0.150    0.6844
            0.175    0.7742
            0.200    0.8441
            0.225    0.8644
            0.250    0.7900
            0.275    0.6147
            0.300    0.4275
            0.325    0.3129
            0.350    0.2708
            0.375    0.2695
            0.400    0.2871
            0.450    0.3419
            0.500    0.4036
            0.550    0.4658
            0.600    0.5263
            0.650    0.5831
            0.700    0.6348
            0.750    0.6799
            0.800    0.7171
            </tableData>
          </table>
        </product>
      </function>
      <function name="aero/force/lift_q_de">
        <description>Lift due to pitch rate and elevator: C_L_q (c/2V) q + C_L_de de</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <sum>
            <product> <value> 3.87 </value> <property>aero/ci2vel</property> <property>velocities/q-aero-rad_sec</property> </product>
            <product> <value> 0.2781 </value> <property>fcs/elevator-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>

    <axis name="ROLL">
      <function name="aero/moment/roll">
        <description>Roll: C_l_b b + (b/2V)(C_l_p p + C_l_r r) + C_l_da da</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <sum>
            <product> <value> -0.0849 </value> <property>aero/beta-rad</property> </product>
            <product> <value> -0.4042 </value> <property>aero/bi2vel</property> <property>velocities/p-aero-rad_sec</property> </product>
            <product> <value> 0.0555 </value> <property>aero/bi2vel</property> <property>velocities/r-aero-rad_sec</property> </product>
            <product> <value> 0.1202 </value> <property>fcs/left-aileron-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>

    <axis name="PITCH">
      <function name="aero/moment/pitch">
        <description>Pitch: C_m0 + C_ma a + C_mq (c/2V) q + C_mde de (alpha clipped to the linear range)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <sum>
            <value> 0.02275 </value>
            <product> <value> -0.4629 </value> <property>aero/alpha-rad</property> </product>
            <product> <value> -1.3012 </value> <property>aero/ci2vel</property> <property>velocities/q-aero-rad_sec</property> </product>
            <product> <value> -0.2292 </value> <property>fcs/elevator-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>

    <axis name="YAW">
      <function name="aero/moment/yaw">
        <description>Yaw: C_n_b b + (b/2V)(C_n_p p + C_n_r r) + C_n_da da</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <sum>
            <product> <value> 0.0283 </value> <property>aero/beta-rad</property> </product>
            <product> <value> 0.004366 </value> <property>aero/bi2vel</property> <property>velocities/p-aero-rad_sec</property> </product>
            <product> <value> -0.072 </value> <property>aero/bi2vel</property> <property>velocities/r-aero-rad_sec</property> </product>
            <product> <value> -0.00339 </value> <property>fcs/left-aileron-pos-rad</property> </product>
          </sum>
        </product>
      </function>
    </axis>
  </aerodynamics>
</fdm_config>
