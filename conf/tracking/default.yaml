# @package tracking
enabled: true       # write run.rrd (rerun recording) and the PNG figure
rrd: run.rrd
figure: satisfaction.png
spawn: false        # also open a live rerun viewer (needs a display)
points: null        # initial states whose certified bound result.json reports, e.g. [[-1,1]]
slice: null         # n > 2: the 2-D slice drawn, e.g. {axes: [0, 1], at: [0.0, 0.0]} (others fixed); null: the central one
